// Damped pendulum (paper Eq. 16), src/system/pendulum.rs, the same operations in the same
// order. Parameters: [g, b]. Input: the torque u, theta'' = -g sin(theta) - b theta' + u.

const DIM: u32 = 2u;
const N_SWITCH: u32 = 0u;
const N_INPUT: u32 = 1u;
alias State = array<Real, DIM>;

// H = theta_dot^2 / 2 + g (1 - cos theta): the CPU's formula; its cancellation near
// theta = 0 costs f32 a few 1e-7 of g, inside the band (`Wgsl::energy_band`).
fn energy(x: State) -> Real {
    return 0.5 * x[1] * x[1] + param(0u) * (1.0 - m_cos(x[0]));
}

fn switch_value(x: State, i: u32) -> Real {
    return 1.0;
}

fn rhs(x: State, mode: u32) -> State {
    return State(x[1], -param(0u) * m_sin(x[0]) - param(1u) * x[1] + input(0u));
}
