// Products of orthogonal polynomials (src/polynomial.rs): g_alpha = prod_c p_{alpha_c}(u_c),
// u_c = (x_c - lo_c) * scale_c - 1 in [-1, 1]; p_k is the orthonormal Legendre polynomial
// (basis 0) or Chebyshev's T_k (basis 1) by the three-term recurrence, and an angle
// coordinate takes t_0 = 1, t_{2j-1} = sqrt2 cos(j x), t_{2j} = sqrt2 sin(j x) of the
// coordinate itself. The part's data at `base` in `lift` (z_lift.wgsl):
// [lo[D], scale[D], is_angle[D], alphas[M][D]] (small integers, exact in f32).

const SQRT2: f32 = 1.4142135623730951;

// p_k(u) by the recurrence (k >= 1).
fn univariate(u: f32, k: u32, basis: u32) -> f32 {
    var p0 = 1.0;
    var p1 = u;
    for (var j = 1u; j < k; j++) {
        let jf = f32(j);
        var p2: f32;
        if (basis == 0u) {
            p2 = ((2.0 * jf + 1.0) * u * p1 - jf * p0) / (jf + 1.0);
        } else {
            p2 = 2.0 * u * p1 - p0;
        }
        p0 = p1;
        p1 = p2;
    }
    if (basis == 0u) {
        return p1 * sqrt(2.0 * f32(k) + 1.0);
    }
    return p1;
}

// (sin x, cos x) to a few ulp on every adapter (WGSL only bounds sin and cos to 2^-11
// absolutely): x reduced by pi/2 in two parts (Cody-Waite), then Taylor polynomials on
// |r| <= pi/4 (truncation below 4e-9).
fn sin_cos(x: f32) -> vec2<f32> {
    let q = round(x * 0.63661977236758134);
    let r = (x - q * 1.5707963705062866) + q * 4.3711388286737929e-8;
    let r2 = r * r;
    let s = r * (1.0 + r2 * (-1.6666667e-1 + r2 * (8.3333333e-3 + r2 * (-1.9841270e-4 + r2 * 2.7557319e-6))));
    let c = 1.0 + r2 * (-0.5 + r2 * (4.1666667e-2 + r2 * (-1.3888889e-3 + r2 * (2.4801587e-5 - r2 * 2.7557319e-7))));
    let quadrant = i32(q) & 3;
    if (quadrant == 0) {
        return vec2<f32>(s, c);
    } else if (quadrant == 1) {
        return vec2<f32>(c, -s);
    } else if (quadrant == 2) {
        return vec2<f32>(-s, -c);
    }
    return vec2<f32>(-c, s);
}

// t_k(x) (k >= 1): sin and cos of j x by the angle-addition recurrence, as on the CPU.
fn trigonometric(x: f32, k: u32) -> f32 {
    let one = sin_cos(x);
    var s = 0.0;
    var c = 1.0;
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

fn poly_value(which: u32, row: u32, j: u32, base: u32, basis: u32) -> f32 {
    let alpha = base + 3u * LIFT_DIM + j * LIFT_DIM;
    var v = 1.0;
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
