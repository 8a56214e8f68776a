//! Progress bars for the library's [`Progress`] reports.

use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use bkde::util::progress::Progress;

/// Draws the library's progress with indicatif; hidden when stderr is not a terminal,
/// where a status line is printed at most every [`LOG_EVERY`] instead (long runs in CI
/// logs or under nohup are not silent for minutes).
pub struct Bars {
    current: Mutex<Option<(ProgressBar, Instant)>>,
    /// `None` on a terminal; else when the last status line was printed.
    log: Option<Mutex<Instant>>,
}

/// Interval of the status lines when stderr is not a terminal.
const LOG_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

impl Bars {
    pub fn new() -> Self {
        use std::io::IsTerminal;
        Self {
            current: Mutex::new(None),
            log: (!std::io::stderr().is_terminal()).then(|| Mutex::new(Instant::now())),
        }
    }

    /// Prints the bar's state as a line when not on a terminal and it is time to.
    fn log_line(&self, bar: &ProgressBar) {
        let Some(last) = &self.log else { return };
        let Ok(mut last) = last.lock() else { return };
        if last.elapsed() >= LOG_EVERY {
            *last = Instant::now();
            match bar.length() {
                Some(len) => eprintln!("{} [{}/{len}]", bar.message(), bar.position()),
                None => eprintln!("{}", bar.message()),
            }
        }
    }
}

impl Progress for Bars {
    fn begin(&self, phase: &str, total: Option<u64>) {
        let bar = match total {
            Some(n) => ProgressBar::new(n).with_style(
                ProgressStyle::with_template(
                    "{msg:40} [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            ),
            None => ProgressBar::new_spinner().with_style(
                ProgressStyle::with_template("{spinner} {msg:40} ({elapsed})")
                    .unwrap_or_else(|_| ProgressStyle::default_spinner()),
            ),
        };
        bar.set_message(phase.to_string());
        bar.enable_steady_tick(std::time::Duration::from_millis(120));
        if let Ok(mut cur) = self.current.lock() {
            *cur = Some((bar, Instant::now()));
        }
    }
    fn advance(&self, done: u64) {
        if let Ok(cur) = self.current.lock() {
            if let Some((bar, _)) = cur.as_ref() {
                bar.set_position(done);
                self.log_line(bar);
            }
        }
    }
    fn message(&self, msg: &str) {
        if let Ok(cur) = self.current.lock() {
            if let Some((bar, _)) = cur.as_ref() {
                let phase = bar.message();
                let phase = phase.split(" | ").next().unwrap_or_default().to_string();
                bar.set_message(format!("{phase} | {msg}"));
                self.log_line(bar);
            }
        }
    }
    fn finish(&self) {
        if let Ok(mut cur) = self.current.lock() {
            if let Some((bar, t)) = cur.take() {
                bar.finish_and_clear();
                log::info!(
                    "{} done in {:.2} s",
                    bar.message(),
                    t.elapsed().as_secs_f64()
                );
            }
        }
    }
}
