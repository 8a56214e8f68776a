// Switch observables (src/switching.rs) in the Gram kernel: r q_k(x), with r the switch
// value or integral the drift pass (switch_pre.wgsl) wrote for this row, and q_k the
// constant (degree 0), or [x, 1] (degree 1), or [x, g_alpha] (Legendre, degree 2 and
// more, by poly_value). Column j runs over (t, switch i, multiplier k), k fastest: t the
// drift time (values) or the moment m = 0, 1 (integrals). The part's data at `base` in
// `lift` (z_lift.wgsl): [n_taus, n_mult, degree > 0, form (0 values, 1 integrals),
// taus[n_taus], then the multipliers' polynomial data]. `switch_r` holds, per row of x_in
// then of fx_in (`gp.n` rows each), the row's t-major values of r.

@group(0) @binding(7) var<storage, read> switch_r: array<Real>;

fn switch_obs(which: u32, row: u32, j: u32, base: u32) -> Real {
    let n_taus = u32(lift[base]);
    let n_mult = u32(lift[base + 1u]);
    var per_switch = n_taus;
    if (lift[base + 3u] > 0.5) {
        per_switch = 2u;
    }
    let t = j / (N_SWITCH * n_mult);
    let rest = j % (N_SWITCH * n_mult);
    let i = rest / n_mult;
    let k = rest % n_mult;
    let n_r = per_switch * N_SWITCH;
    let r = switch_r[(which * gp.n + row) * n_r + t * N_SWITCH + i];
    var q: Real = 1.0;
    if (lift[base + 2u] > 0.5 && k < DIM) {
        q = state_value(which, row, k);
    } else if (n_mult > DIM + 1u) {
        q = poly_value(which, row, k - DIM, base + 4u + n_taus, 0u);
    }
    return r * q;
}
