//! Small things every layer uses: named choices ([`choice`]), progress reports
//! ([`progress`]), stage timings ([`timings`]) and memory checks before allocation
//! ([`memory`]).

pub mod choice;
pub mod memory;
pub mod progress;
pub mod timings;
