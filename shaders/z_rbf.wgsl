// Gram rows lifted in the shader by the RBF dictionary (src/observables.rs), so Z is never
// stored: z = [x, g_1(u), ..., g_M(u)], u_c = (x_c - lo_c) * inv_width_c, r_j = |u - c_j|,
// g_j = exp(-gamma r_j^2) (RBF_KERNEL 0, Gaussian) or r_j^2 ln r_j (RBF_KERNEL 1, thin-plate
// spline, 0 at the centre). `rbf` holds [gamma, lo[D], inv_width[D], centres[M][D]].

@group(0) @binding(1) var<storage, read> x_in: array<f32>;
@group(0) @binding(2) var<storage, read> fx_in: array<f32>;
@group(0) @binding(3) var<storage, read> rbf: array<f32>;

fn state_value(which: u32, row: u32, c: u32) -> f32 {
    if (which == 0u) {
        return x_in[row * RBF_DIM + c];
    }
    return fx_in[row * RBF_DIM + c];
}

fn load_z(which: u32, row: u32, col: u32) -> f32 {
    if (col < RBF_DIM) {
        return state_value(which, row, col);
    }
    let centre = 1u + 2u * RBF_DIM + (col - RBF_DIM) * RBF_DIM;
    var r2 = 0.0;
    for (var c = 0u; c < RBF_DIM; c++) {
        let u = (state_value(which, row, c) - rbf[1u + c]) * rbf[1u + RBF_DIM + c];
        let d = u - rbf[centre + c];
        r2 += d * d;
    }
    if (RBF_KERNEL == 0u) {
        return exp(-rbf[0] * r2);
    }
    // r^2 ln r = r^2 ln(r^2) / 2; log's absolute error (2^-21 near 1, 3 ulp elsewhere) times
    // r^2 <= D keeps the value's error a few ulp of its range.
    return select(0.0, 0.5 * r2 * log(r2), r2 > 0.0);
}
