// The drift of the switch observables (src/switching.rs): the state moved by one step of
// tau of the system's right-hand side (each evaluation in its point's mode), a midpoint
// step for the values and a classic RK4 step for the integrals; and the moments of a
// linear piece's positive part. The drift pass (switch_pre.wgsl) calls them; the Gram
// kernel reads what the pass wrote (z_switch.wgsl).

fn switch_drift(x: State, tau: Real, rk4: bool) -> State {
    let k1 = rhs(x, mode_of(x));
    var at: State;
    for (var c = 0u; c < DIM; c++) {
        at[c] = x[c] + 0.5 * tau * k1[c];
    }
    let k2 = rhs(at, mode_of(at));
    var out: State;
    if (!rk4) {
        for (var c = 0u; c < DIM; c++) {
            out[c] = x[c] + tau * k2[c];
        }
        return out;
    }
    for (var c = 0u; c < DIM; c++) {
        at[c] = x[c] + 0.5 * tau * k2[c];
    }
    let k3 = rhs(at, mode_of(at));
    for (var c = 0u; c < DIM; c++) {
        at[c] = x[c] + tau * k3[c];
    }
    let k4 = rhs(at, mode_of(at));
    for (var c = 0u; c < DIM; c++) {
        out[c] = x[c] + tau / 6.0 * (k1[c] + 2.0 * k2[c] + 2.0 * k3[c] + k4[c]);
    }
    return out;
}

// int max(l, 0) (m = 0) or int (1 - u) max(l, 0) (m = 1) over [u0, u1], l linear from a
// to b (src/switching.rs, hinge_moments).
fn hinge_moment(u0: Real, u1: Real, a: Real, b: Real, m: u32) -> Real {
    var c0 = u0;
    var l0 = a;
    var c1 = u1;
    var l1 = b;
    if (a <= 0.0 && b <= 0.0) {
        return 0.0;
    }
    if (a < 0.0 || b < 0.0) {
        let uc = u0 + (u1 - u0) * a / (a - b);
        if (a > 0.0) {
            c1 = uc;
            l1 = 0.0;
        } else {
            c0 = uc;
            l0 = 0.0;
        }
    }
    let h = c1 - c0;
    if (m == 0u) {
        return h * (l0 + l1) * 0.5;
    }
    let mid = 0.5 * (c0 + c1);
    return h / 6.0 * ((1.0 - c0) * l0 + 2.0 * (1.0 - mid) * (l0 + l1) + (1.0 - c1) * l1);
}
