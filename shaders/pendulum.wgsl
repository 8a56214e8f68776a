// Damped pendulum (paper Eq. 16), src/system/pendulum.rs. Parameters: [g, b]. Input: the
// torque u, theta'' = -g sin(theta) - b theta' + u.

const DIM: u32 = 2u;
const N_SWITCH: u32 = 0u;
const N_INPUT: u32 = 1u;
alias State = array<f32, DIM>;

// H = theta_dot^2 / 2 + g (1 - cos theta), written as 2 g sin^2(theta / 2) to avoid the
// cancellation of 1 - cos in f32.
fn energy(x: State) -> f32 {
    let s = sin(0.5 * x[0]);
    return 0.5 * x[1] * x[1] + 2.0 * param(0u) * s * s;
}

fn switch_value(x: State, i: u32) -> f32 {
    return 1.0;
}

fn rhs(x: State, mode: u32) -> State {
    return State(x[1], -param(0u) * sin(x[0]) - param(1u) * x[1] + input(0u));
}
