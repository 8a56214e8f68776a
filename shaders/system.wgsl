// The interface every system file implements, and the parameters it reads.
//
// A system file defines:
//   const DIM: u32;            state dimension
//   const N_SWITCH: u32;       number of switching surfaces s_i(x) (0 for smooth systems)
//   alias State = array<f32, DIM>;
//   fn energy(x: State) -> f32
//   fn switch_value(x: State, i: u32) -> f32      (s_i; the mode bit i is set when s_i >= 0)
//   fn rhs(x: State, mode: u32) -> State          (the right-hand side frozen in `mode`)
//   const N_INPUT: u32;        number of inputs (0 for a system without)
// mirroring `System::{dim, n_switches, energy, switch_values, rhs}` in src/system/.
// `rhs` and `switch_value` read the input held over the step through `input(i)`
// (`System::{rhs_forced, switch_values_forced}`); it is zero unless the forced flow kernel
// set it, and a zero input must leave them what they are without one.
// Parameter values come from the host (`System::wgsl().params`), so dt/damping overrides
// need no new shader.

struct SysParams {
    p: array<vec4<f32>, 4>,
}

@group(0) @binding(0) var<uniform> sys_params: SysParams;

fn param(i: u32) -> f32 {
    return sys_params.p[i / 4u][i % 4u];
}

// The input held over the current flow step (at most 4 values), per invocation.
var<private> held_input: array<f32, 4>;

fn input(i: u32) -> f32 {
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
