// Products of orthogonal polynomials (src/polynomial.rs): g_alpha = prod_c p_{alpha_c}(u_c),
// u_c = (x_c - lo_c) * scale_c - 1 in [-1, 1]; p_k is the orthonormal Legendre polynomial
// (basis 0) or Chebyshev's T_k (basis 1) by the three-term recurrence, and an angle
// coordinate takes t_0 = 1, t_{2j-1} = sqrt2 cos(j x), t_{2j} = sqrt2 sin(j x) of the
// coordinate itself. The part's data at `base` in `lift` (z_lift.wgsl):
// [lo[D], scale[D], is_angle[D], alphas[M][D]] (small integers, exact in `Real`). The sine
// and cosine of an angle are math_f64.wgsl's (or math_f32.wgsl's Cody–Waite pair, since
// WGSL bounds its f32 `sin`/`cos` only to 2^-11).

const SQRT2: Real = 1.4142135623730951;

// p_k(u) by the recurrence (k >= 1).
fn univariate(u: Real, k: u32, basis: u32) -> Real {
    var p0: Real = 1.0;
    var p1 = u;
    for (var j = 1u; j < k; j++) {
        let jf = Real(j);
        var p2: Real;
        if (basis == 0u) {
            p2 = ((2.0 * jf + 1.0) * u * p1 - jf * p0) / (jf + 1.0);
        } else {
            p2 = 2.0 * u * p1 - p0;
        }
        p0 = p1;
        p1 = p2;
    }
    if (basis == 0u) {
        return p1 * sqrt(2.0 * Real(k) + 1.0);
    }
    return p1;
}

// t_k(x) (k >= 1): sin and cos of j x by the angle-addition recurrence, as on the CPU.
fn trigonometric(x: Real, k: u32) -> Real {
    let one = m_sin_cos(x);
    var s: Real = 0.0;
    var c: Real = 1.0;
    let j = (k + 1u) / 2u;
    for (var i = 0u; i < j; i++) {
        let s_next = s * one.y + c * one.x;
        c = c * one.y - s * one.x;
        s = s_next;
    }
    if ((k & 1u) == 1u) {
        return SQRT2 * c;
    }
    return SQRT2 * s;
}

fn poly_value(which: u32, row: u32, j: u32, base: u32, basis: u32) -> Real {
    let alpha = base + 3u * LIFT_DIM + j * LIFT_DIM;
    var v: Real = 1.0;
    for (var c = 0u; c < LIFT_DIM; c++) {
        let k = u32(lift[alpha + c]);
        if (k > 0u) {
            let x = state_value(which, row, c);
            if (lift[base + 2u * LIFT_DIM + c] > 0.5) {
                v *= trigonometric(x, k);
            } else {
                v *= univariate((x - lift[base + c]) * lift[base + LIFT_DIM + c] - 1.0, k, basis);
            }
        }
    }
    return v;
}
