// The interface every system file implements, and the parameters it reads.
//
// A system file defines:
//   const DIM: u32;            state dimension
//   const N_SWITCH: u32;       number of switching surfaces s_i(x) (0 for smooth systems)
//   alias State = array<Real, DIM>;
//   fn energy(x: State) -> Real
//   fn switch_value(x: State, i: u32) -> Real     (s_i; the mode bit i is set when s_i >= 0)
//   fn rhs(x: State, mode: u32) -> State          (the right-hand side frozen in `mode`)
//   const N_INPUT: u32;        number of inputs (0 for a system without)
// mirroring `System::{dim, n_switches, energy, switch_values, rhs}` in src/system/.
// `Real` is f64 or f32 (the generated header: `--gpu-precision`), and the elementary
// functions are math_f64.wgsl's or math_f32.wgsl's `m_sin`, `m_exp`, ... under one name.
// `rhs` and `switch_value` read the input held over the step through `input(i)`
// (`System::{rhs_forced, switch_values_forced}`); it is zero unless the forced flow kernel
// set it, and a zero input must leave them what they are without one.
// Parameter values come from the host (`System::wgsl().params`, in `Real`), so dt/damping
// overrides need no new shader.

@group(0) @binding(0) var<storage, read> sys_params: array<Real>;

fn param(i: u32) -> Real {
    return sys_params[i];
}

// The input held over the current flow step (at most 4 values), per invocation.
var<private> held_input: array<Real, 4>;

fn input(i: u32) -> Real {
    return held_input[i];
}

fn mode_of(x: State) -> u32 {
    var m = 0u;
    for (var i = 0u; i < N_SWITCH; i++) {
        if (switch_value(x, i) >= 0.0) {
            m |= 1u << i;
        }
    }
    return m;
}
