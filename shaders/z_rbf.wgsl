// Radial observables (src/observables.rs): u_c = (x_c - lo_c) * inv_width_c,
// r_j = |u - c_j|, g_j = exp(-gamma r_j^2) (kernel 0, Gaussian) or r_j^2 ln r_j (kernel 1,
// thin-plate spline, 0 at the centre). The part's data at `base` in `lift` (z_lift.wgsl):
// [gamma, lo[D], inv_width[D], centres[M][D]].

fn rbf_value(which: u32, row: u32, j: u32, base: u32, kernel: u32) -> Real {
    let centre = base + 1u + 2u * LIFT_DIM + j * LIFT_DIM;
    var r2: Real = 0.0;
    for (var c = 0u; c < LIFT_DIM; c++) {
        let u = (state_value(which, row, c) - lift[base + 1u + c]) * lift[base + 1u + LIFT_DIM + c];
        let d = u - lift[centre + c];
        r2 += d * d;
    }
    if (kernel == 0u) {
        return m_exp(-lift[base] * r2);
    }
    // r^2 ln r = r^2 ln(r^2) / 2 (in f32, log's absolute error, 2^-21 near 1 and 3 ulp
    // elsewhere, times r^2 <= D keeps the value's error a few ulp of its range).
    if (r2 > 0.0) {
        return 0.5 * r2 * m_log(r2);
    }
    return 0.0;
}
