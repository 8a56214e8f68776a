// The elementary functions of math_f64.wgsl under the same names for the f32 kernels
// (`--gpu-precision f32`): WGSL's f32 built-ins, whose error the WGSL specification bounds
// (sin and cos to 2^-11 absolute on [-pi, pi], exp and log to 3 + 2|x| ulp), and the
// Cody–Waite sine and cosine the trigonometric dictionary needs to a few ulp.

fn m_sin(x: f32) -> f32 {
    return sin(x);
}

fn m_cos(x: f32) -> f32 {
    return cos(x);
}

fn m_tan(x: f32) -> f32 {
    return tan(x);
}

fn m_asin(x: f32) -> f32 {
    return asin(x);
}

fn m_acos(x: f32) -> f32 {
    return acos(x);
}

fn m_atan(x: f32) -> f32 {
    return atan(x);
}

fn m_atan2(y: f32, x: f32) -> f32 {
    return atan2(y, x);
}

fn m_sinh(x: f32) -> f32 {
    return sinh(x);
}

fn m_cosh(x: f32) -> f32 {
    return cosh(x);
}

fn m_tanh(x: f32) -> f32 {
    return tanh(x);
}

fn m_exp(x: f32) -> f32 {
    return exp(x);
}

fn m_log(x: f32) -> f32 {
    return log(x);
}

fn m_log2(x: f32) -> f32 {
    return log2(x);
}

fn m_log10(x: f32) -> f32 {
    return log(x) * 0.4342945;
}

fn m_pow(x: f32, y: f32) -> f32 {
    return pow(x, y);
}

fn m_cbrt(x: f32) -> f32 {
    return sign(x) * pow(abs(x), 0.33333334);
}

fn m_hypot(x: f32, y: f32) -> f32 {
    return length(vec2<f32>(x, y));
}

fn m_radians(x: f32) -> f32 {
    return radians(x);
}

fn m_degrees(x: f32) -> f32 {
    return degrees(x);
}

// (sin x, cos x) to a few ulp: x reduced by pi/2 in two parts (Cody–Waite), then Taylor
// polynomials on |r| <= pi/4 (truncation below 4e-9).
fn m_sin_cos(x: f32) -> vec2<f32> {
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
