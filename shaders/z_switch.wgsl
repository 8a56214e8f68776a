// Switch observables (src/switching.rs), lifted with the system's own WGSL piece:
// g = max(s_i(x_t), 0) q_k(x), x_t = x + tau f(x + tau f(x) / 2) (each f in its point's
// mode), q_k the constant (degree 0), or [x, 1] (degree 1), or [x, g_alpha] (Legendre,
// degree 2 and more, by poly_value). Column j runs over (tau, switch i, multiplier k),
// k fastest. The part's data at `base` in `lift` (z_lift.wgsl):
// [n_taus, n_mult, degree > 0, taus[n_taus], then the multipliers' polynomial data].

fn switch_obs(which: u32, row: u32, j: u32, base: u32) -> f32 {
    let n_taus = u32(lift[base]);
    let n_mult = u32(lift[base + 1u]);
    let t = j / (N_SWITCH * n_mult);
    let rest = j % (N_SWITCH * n_mult);
    let i = rest / n_mult;
    let k = rest % n_mult;
    var x: State;
    for (var c = 0u; c < DIM; c++) {
        x[c] = state_value(which, row, c);
    }
    let tau = lift[base + 3u + t];
    let f = rhs(x, mode_of(x));
    var mid: State;
    for (var c = 0u; c < DIM; c++) {
        mid[c] = x[c] + 0.5 * tau * f[c];
    }
    let f_mid = rhs(mid, mode_of(mid));
    var drifted: State;
    for (var c = 0u; c < DIM; c++) {
        drifted[c] = x[c] + tau * f_mid[c];
    }
    let r = max(switch_value(drifted, i), 0.0);
    var q = 1.0;
    if (lift[base + 2u] > 0.5 && k < DIM) {
        q = x[k];
    } else if (n_mult > DIM + 1u) {
        q = poly_value(which, row, k - DIM, base + 3u + n_taus, 0u);
    }
    return r * q;
}
