// Switch observables (src/switching.rs), lifted with the system's own WGSL piece, times
// q_k(x): the constant (degree 0), or [x, 1] (degree 1), or [x, g_alpha] (Legendre, degree
// 2 and more, by poly_value). Two forms:
//  - values: max(s_i(x_t), 0), x_t = x + tau f(x + tau f(x) / 2) (each f in its point's
//    mode); column j runs over (tau, switch i, multiplier k), k fastest;
//  - integrals: int_0^1 (1 - u)^m max(s_i(u), 0) du, m = 0, 1, of the piecewise-linear
//    interpolant of s_i through the states RK4-drifted to each tau; column j runs over
//    (m, switch i, multiplier k), k fastest.
// The part's data at `base` in `lift` (z_lift.wgsl):
// [n_taus, n_mult, degree > 0, form (0 values, 1 integrals), taus[n_taus], then the
// multipliers' polynomial data].

fn switch_drift(x: State, tau: f32, rk4: bool) -> State {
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
fn hinge_moment(u0: f32, u1: f32, a: f32, b: f32, m: u32) -> f32 {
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

fn switch_obs(which: u32, row: u32, j: u32, base: u32) -> f32 {
    let n_taus = u32(lift[base]);
    let n_mult = u32(lift[base + 1u]);
    let integrals = lift[base + 3u] > 0.5;
    let t = j / (N_SWITCH * n_mult);
    let rest = j % (N_SWITCH * n_mult);
    let i = rest / n_mult;
    let k = rest % n_mult;
    var x: State;
    for (var c = 0u; c < DIM; c++) {
        x[c] = state_value(which, row, c);
    }
    var r = 0.0;
    if (integrals) {
        let last = f32(n_taus - 1u);
        var prev = switch_value(switch_drift(x, lift[base + 4u], true), i);
        for (var tj = 1u; tj < n_taus; tj++) {
            let s = switch_value(switch_drift(x, lift[base + 4u + tj], true), i);
            r += hinge_moment(f32(tj - 1u) / last, f32(tj) / last, prev, s, t);
            prev = s;
        }
    } else {
        r = max(switch_value(switch_drift(x, lift[base + 4u + t], false), i), 0.0);
    }
    var q = 1.0;
    if (lift[base + 2u] > 0.5 && k < DIM) {
        q = x[k];
    } else if (n_mult > DIM + 1u) {
        q = poly_value(which, row, k - DIM, base + 4u + n_taus, 0u);
    }
    return r * q;
}
