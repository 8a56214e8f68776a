// Elementary functions in f64 for the kernels of the f64 GPU path (docs/gpu.md, "Elementary
// functions in f64"). SPIR-V's GLSL.std.450 set defines sin, cos, tan, asin, acos, atan,
// atan2, sinh, cosh, tanh, exp, exp2, log, log2 and pow for 16- and 32-bit floats only; what
// it defines for f64 and the kernels use natively is exact or correctly rounded: abs, min,
// max, floor, round, sqrt and ldexp (with add, multiply and divide). WGSL's fma exists for
// f64 but is not promised fused (lavapipe's is not), and its frexp gives an f64's exponent
// as an i64, which would need SHADER_INT64 too: neither is used. Everything else is here, as
// `m_<name>` (`math_f32.wgsl` maps the same names to WGSL's f32 built-ins, so a piece of
// WGSL is written once for both precisions).
//
// Algorithms and coefficients: fdlibm 5.3 (Sun Microsystems, 1993, as kept in FreeBSD's
// msun), written here without access to the bits of a double: `m_frexp` (exact scalings by
// powers of two) and ldexp take the exponent, and Dekker's products of Veltkamp halves the
// exact residuals that fdlibm gets by clearing low words. Arguments of sin, cos and tan are
// reduced by Cody–Waite with pi/2 in three 33-bit parts (|x| < 2^20 pi/2) or, beyond, by a
// Payne–Hanek reduction with 2/pi in 24-bit limbs (fdlibm's table); ln is computed as an
// unevaluated pair hi + lo (~2^-60 relative), from which log2, log10 and pow are taken. The
// ulp error of each function against the host's libm, measured by tests/gpu_math.rs, is in
// docs/gpu.md. Subnormal results are not kept to the last bit (ldexp rounds them once more).

const M_LN2_HI: f64 = 6.93147180369123816490e-01;
const M_LN2_LO: f64 = 1.90821492927058770002e-10;
const M_INV_LN2: f64 = 1.44269504088896338700e+00;
const M_SQRT_HALF: f64 = 0.70710678118654752440;
const M_PIO2_HI: f64 = 1.57079632679489655800e+00;
const M_PIO2_LO: f64 = 6.12323399573676603587e-17;
const M_PIO4: f64 = 7.85398163397448278999e-01;
const M_PIO4_LO: f64 = 3.06161699786838301793e-17;
const M_PI: f64 = 3.1415926535897931160e+00;
const M_PI_LO: f64 = 1.2246467991473531772e-16;
const M_MAX: f64 = 1.7976931348623157e308;

// Shader compilers may apply real-number algebra to float code that is not marked precise
// (Mesa's NIR, measured on lavapipe: x != x becomes false, x - x becomes 0, and
// b - ((a + b) - a) becomes 0, which zeroes the error term of every two-sum in here).
// `m_opaque(x)` is x to every compiler that cannot prove f32(x) is never the one NaN
// pattern 0x7fc00001 (for that NaN it gives 0, and a NaN error term is never used): no
// rewrite sees through it. It guards each error-free transformation below; NaN tests and
// NaN results go through the bits of f32(x) for the same reason.
fn m_opaque(x: f64) -> f64 {
    return select(x, 0.0, bitcast<u32>(f32(x)) == 0x7fc00001u);
}

fn m_is_nan(x: f64) -> bool {
    // f32(x) is NaN exactly when x is (a finite double too large for an f32 gives inf).
    return (bitcast<u32>(f32(x)) & 0x7fffffffu) > 0x7f800000u;
}

// p + e = a b exactly, p = fl(a b), by Dekker's product of Veltkamp halves (2^27 + 1)
// (|a|, |b| < 2^995 and no underflow, as everywhere it is used here). WGSL's fma would do it
// in one instruction, but WGSL does not promise a fused fma and lavapipe's f64 fma is not
// (fma(x, x, -x x) is 0 there, measured by tests/gpu_math.rs).
fn m_split(a: f64) -> vec2<f64> {
    let t = m_opaque(134217729.0 * a);
    let hi = m_opaque(t - m_opaque(t - a));
    return vec2<f64>(hi, a - hi);
}

fn m_two_prod(a: f64, b: f64) -> vec2<f64> {
    let p = m_opaque(a * b);
    let sa = m_split(a);
    let sb = m_split(b);
    return vec2<f64>(p, ((sa.x * sb.x - p) + sa.x * sb.y + sa.y * sb.x) + sa.y * sb.y);
}

// A quiet NaN, computed from x so that no compiler folds it to something else.
fn m_nan(x: f64) -> f64 {
    return f64(bitcast<f32>(0x7fc00000u | (bitcast<u32>(f32(x)) & 0u)));
}

fn m_is_finite(x: f64) -> bool {
    return abs(x) <= M_MAX;
}

// Whether x is negative or -0 (1 / -0 = -inf).
fn m_sign_bit(x: f64) -> bool {
    return x < 0.0 || (x == 0.0 && 1.0 / x < 0.0);
}

// x = fract 2^exp, fract in [0.5, 1) (x finite, not 0). WGSL's frexp gives an f64's
// exponent as an i64, which needs SHADER_INT64 besides SHADER_F64; this takes it by a binary
// search of exact scalings by powers of two instead.
struct Frexp {
    fract: f64,
    exp: i32,
}

fn m_frexp(x: f64) -> Frexp {
    var a = abs(x);
    var e = 0;
    if (a < 2.2250738585072014e-308) {
        a *= 18014398509481984.0;
        e = -54;
    }
    var s = 512;
    while (s >= 1) {
        if (a >= ldexp(1.0lf, s)) {
            a = ldexp(a, -s);
            e += s;
        }
        if (a < ldexp(1.0lf, -s + 1)) {
            a = ldexp(a, s);
            e -= s;
        }
        s /= 2;
    }
    // a in [1, 2) now (a step down may leave it in [0.5, 1): one more up).
    if (a < 1.0) {
        a *= 2.0;
        e -= 1;
    }
    var out = Frexp(0.5 * a, e + 1);
    if (x < 0.0) {
        out.fract = -out.fract;
    }
    return out;
}

// x * 2^k for any k a double's exponent can reach (2^k alone may overflow).
fn m_scale(x: f64, k: i32) -> f64 {
    let h = k / 2;
    return ldexp(ldexp(x, h), k - h);
}

// ---- exp ----

// exp(x + t), t a small tail (the low part of a double-double argument, or -ln2_lo), by
// fdlibm's e_exp.c: x = k ln2 + r, |r| <= ln2 / 2, and the rational form of exp(r).
fn m_exp_tail(x: f64, t: f64) -> f64 {
    if (m_is_nan(x)) {
        return x;
    }
    if (x > 7.09782712893383973096e+02) {
        return x * M_MAX;
    }
    if (x < -7.45133219101941108420e+02) {
        return 0.0;
    }
    if (abs(x) < 3.725290298461914e-09) {
        return 1.0 + (x + t);
    }
    let k = round(x * M_INV_LN2);
    let hi = x - k * M_LN2_HI;
    let lo = k * M_LN2_LO - t;
    let r = hi - lo;
    let rr = r * r;
    let c = r - rr * (1.66666666666666019037e-01 + rr * (-2.77777777770155933842e-03
        + rr * (6.61375632143793436117e-05 + rr * (-1.65339022054652515390e-06
        + rr * 4.13813679705723846039e-08))));
    let y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    return m_scale(y, i32(k));
}

fn m_exp(x: f64) -> f64 {
    return m_exp_tail(x, 0.0);
}

// exp(x) - 1 without cancellation (fdlibm's s_expm1.c).
fn m_expm1(x_in: f64) -> f64 {
    var x = x_in;
    if (m_is_nan(x)) {
        return x;
    }
    if (x > 7.09782712893383973096e+02) {
        return x * M_MAX;
    }
    if (x < -38.816242111356935) {
        return -1.0;
    }
    let ax = abs(x);
    if (ax < 5.551115123125783e-17) {
        return x;
    }
    var k: f64 = 0.0;
    var c: f64 = 0.0;
    if (ax > 0.34657359027997264) {
        k = round(x * M_INV_LN2);
        let hi = x - k * M_LN2_HI;
        let lo = k * M_LN2_LO;
        x = m_opaque(hi - lo);
        c = (hi - x) - lo;
    }
    let hfx = 0.5 * x;
    let hxs = x * hfx;
    let r1 = 1.0 + hxs * (-3.33333333333331316428e-02 + hxs * (1.58730158725481460165e-03
        + hxs * (-7.93650757867487942473e-05 + hxs * (4.00821782732936239552e-06
        + hxs * -2.01099218183624371326e-07))));
    let t = 3.0 - r1 * hfx;
    var e = hxs * ((r1 - t) / (6.0 - x * t));
    if (k == 0.0) {
        return x - (x * e - hxs);
    }
    e = x * (e - c) - c;
    e -= hxs;
    if (k == -1.0) {
        return 0.5 * (x - e) - 0.5;
    }
    if (k == 1.0) {
        if (x < -0.25) {
            return -2.0 * (e - (x + 0.5));
        }
        return 1.0 + 2.0 * (x - e);
    }
    let ki = i32(k);
    if (ki < 0 || ki > 56) {
        return m_scale(x - e + 1.0, ki) - 1.0;
    }
    let uf = ldexp(1.0lf, -ki);
    if (ki < 20) {
        return ldexp(x - e + (1.0 - uf), ki);
    }
    return ldexp(x - (e + uf) + 1.0, ki);
}

// ---- logarithms ----

// ln(x) = hi + lo for finite x > 0: x = 2^k m, m in [sqrt(1/2), sqrt(2)), f = m - 1 (exact),
// ln m = 2 atanh(s) = 2 s + s R(s^2), s = f / (2 + f) (fdlibm's e_log.c polynomial R, with
// s carried as s_hi + s_lo through an exact residual).
fn m_ln_dd(x: f64) -> vec2<f64> {
    let fr = m_frexp(x);
    var m = fr.fract;
    var k = f64(fr.exp);
    if (m < M_SQRT_HALF) {
        m *= 2.0;
        k -= 1.0;
    }
    let f = m - 1.0;
    // 2 + f = d + d_err exactly.
    let d = m_opaque(2.0 + f);
    let d_err = f - (d - 2.0);
    let s = f / d;
    // f - s d exactly (f - fl(s d) is exact: s d is within an ulp of f).
    let sd = m_two_prod(s, d);
    let s_lo = (((f - sd.x) - sd.y) - s * d_err) / d;
    let z = s * s;
    let w = z * z;
    let t1 = w * (3.999999999940941908e-01 + w * (2.222219843214978396e-01
        + w * 1.531383769920937332e-01));
    let t2 = z * (6.666666666666735130e-01 + w * (2.857142874366239149e-01
        + w * (1.818357216161805012e-01 + w * 1.479819860511658591e-01)));
    let r = t1 + t2;
    // k ln2_hi is exact (ln2_hi has 32 significant bits), as is 2 s.
    let a = k * M_LN2_HI;
    let b = 2.0 * s;
    let hi = m_opaque(a + b);
    var err = b - (hi - a);
    if (abs(b) > abs(a)) {
        err = a - (hi - b);
    }
    let tail = err + (k * M_LN2_LO + (2.0 * s_lo + s * r));
    let out = m_opaque(hi + tail);
    return vec2<f64>(out, tail - (out - hi));
}

// The special values every logarithm shares: NaN below 0, -inf at 0, +inf at +inf.
fn m_log_special(x: f64) -> vec2<f64> {
    if (m_is_nan(x)) {
        return vec2<f64>(1.0, x);
    }
    if (x < 0.0) {
        return vec2<f64>(1.0, m_nan(x));
    }
    if (x == 0.0) {
        return vec2<f64>(1.0, -1.0 / abs(x));
    }
    if (x > M_MAX) {
        return vec2<f64>(1.0, x);
    }
    return vec2<f64>(0.0, 0.0);
}

fn m_log(x: f64) -> f64 {
    let special = m_log_special(x);
    if (special.x != 0.0) {
        return special.y;
    }
    return m_ln_dd(x).x;
}

// (hi + lo) (c_hi + c_lo), rounded.
fn m_mul_dd(l: vec2<f64>, c_hi: f64, c_lo: f64) -> f64 {
    let p = m_two_prod(l.x, c_hi);
    return p.x + (p.y + (l.y * c_hi + l.x * c_lo));
}

fn m_log2(x: f64) -> f64 {
    let special = m_log_special(x);
    if (special.x != 0.0) {
        return special.y;
    }
    // 1 / ln 2 as a pair.
    return m_mul_dd(m_ln_dd(x), 1.4426950408889634, 2.0355273740931033e-17);
}

fn m_log10(x: f64) -> f64 {
    let special = m_log_special(x);
    if (special.x != 0.0) {
        return special.y;
    }
    // 1 / ln 10 as a pair.
    return m_mul_dd(m_ln_dd(x), 0.4342944819032518, 1.098319650216765e-17);
}

// ---- pow ----

// Whether y (finite) is an integer, and whether an odd one.
fn m_is_int(y: f64) -> bool {
    return floor(y) == y;
}

fn m_is_odd(y: f64) -> bool {
    return m_is_int(y) && abs(y) < 9007199254740992.0 && floor(0.5 * y) * 2.0 != y;
}

// x^y by C99's rules for the special values, else exp(y ln|x|) with ln|x| as a pair and the
// product y ln|x| exact to its last bit (a Dekker product), the sign from an odd integer y.
fn m_pow(x: f64, y: f64) -> f64 {
    if (y == 0.0 || x == 1.0) {
        return 1.0;
    }
    if (m_is_nan(x) || m_is_nan(y)) {
        return x + y;
    }
    let ax = abs(x);
    if (!m_is_finite(y) || abs(y) >= 1.8446744073709552e19) {
        // |y| >= 2^64 (every such double an even integer): x^y over- or underflows unless
        // |x| = 1, since |ln |x|| >= 2^-53 otherwise.
        if (ax == 1.0) {
            return 1.0;
        }
        if ((ax > 1.0) == (y > 0.0)) {
            return abs(y) * M_MAX;
        }
        return 0.0;
    }
    let odd = m_is_odd(y);
    if (x == 0.0) {
        if (y < 0.0) {
            if (odd) {
                return 1.0 / x;
            }
            return 1.0 / ax;
        }
        if (odd) {
            return x;
        }
        return 0.0;
    }
    if (!m_is_finite(x)) {
        var r = ax;
        if (y < 0.0) {
            r = 1.0 / ax;
        }
        if (x < 0.0 && odd) {
            return -r;
        }
        return r;
    }
    if (x < 0.0 && !m_is_int(y)) {
        return m_nan(x);
    }
    var sign: f64 = 1.0;
    if (x < 0.0 && odd) {
        sign = -1.0;
    }
    let fr = m_frexp(ax);
    if (abs(fr.fract) == 0.5 && m_is_int(y)) {
        // A power of two to an integer power: exact.
        let e = clamp(f64(fr.exp - 1) * y, -2200.0, 2200.0);
        return sign * m_scale(1.0, i32(e));
    }
    let l = m_ln_dd(ax);
    let yl = m_two_prod(y, l.x);
    let p = yl.x;
    if (p > 7.1e2) {
        return sign * (p * M_MAX);
    }
    if (p < -7.5e2) {
        return sign * 0.0;
    }
    let p_lo = yl.y + y * l.y;
    return sign * m_exp_tail(p, p_lo);
}

fn m_cbrt(x: f64) -> f64 {
    if (x == 0.0 || !m_is_finite(x)) {
        return x + x;
    }
    let ax = abs(x);
    let fr = m_frexp(ax);
    // ax = m 2^e, e = 3 q + r, 0 <= r < 3: cbrt(ax) = cbrt(m 2^r) 2^q, m 2^r in [0.5, 4).
    let q = i32(floor(f64(fr.exp) / 3.0));
    let r = fr.exp - 3 * q;
    let a = ldexp(fr.fract, r);
    // A quadratic start (within 3 %) and three Newton steps (error squares each time).
    var t = 0.5 + a * (0.42 - 0.045 * a);
    for (var i = 0; i < 4; i++) {
        t = t - (t * t * t - a) / (3.0 * t * t);
    }
    // One last correction from the exact residual a - t^3 (t^2 as a pair).
    let t2 = m_two_prod(t, t);
    let t3 = m_two_prod(t2.x, t);
    let res = ((a - t3.x) - t3.y) - t2.y * t;
    t = t + res / (3.0 * t2.x);
    let out = ldexp(t, q);
    if (x < 0.0) {
        return -out;
    }
    return out;
}

fn m_hypot(x: f64, y: f64) -> f64 {
    let ax = abs(x);
    let ay = abs(y);
    // C99: an infinite argument gives +inf, even beside a NaN.
    if (ax > M_MAX) {
        return ax;
    }
    if (ay > M_MAX) {
        return ay;
    }
    if (m_is_nan(ax) || m_is_nan(ay)) {
        return ax + ay;
    }
    let a = max(ax, ay);
    let b = min(ax, ay);
    if (b == 0.0) {
        return a;
    }
    // Scale a to [0.5, 1) so the squares cannot overflow or underflow.
    let e = m_frexp(a).exp;
    let sa = ldexp(a, -e);
    let sb = ldexp(b, -e);
    let a2 = m_two_prod(sa, sa);
    let b2 = m_two_prod(sb, sb);
    var h = sqrt(a2.x + (b2.x + (a2.y + b2.y)));
    // One Newton step on the residual a^2 + b^2 - h^2, its large terms exact (a^2 <= h^2 <=
    // 2 a^2, so a2 - h2 is exact by Sterbenz's lemma).
    let h2 = m_two_prod(h, h);
    let res = ((a2.x - h2.x) + b2.x) + ((a2.y + b2.y) - h2.y);
    h = h + res / (2.0 * h);
    return ldexp(h, e);
}

// ---- sin, cos, tan ----

struct Reduced {
    // x = n pi/2 + y0 + y1.
    n: i32,
    y0: f64,
    y1: f64,
}

// 2/pi in 24-bit limbs: 2/pi = sum_j IPIO2[j] 2^(-24 (j + 1)) (fdlibm's two_over_pi, 1,584
// bits: enough for every exponent of a double).
const M_IPIO2 = array<f64, 66>(
    10680707.0, 7228996.0, 1387004.0, 2578385.0, 16069853.0, 12639074.0, 9804092.0, 4427841.0,
    16666979.0, 11263675.0, 12935607.0, 2387514.0, 4345298.0, 14681673.0, 3074569.0, 13734428.0,
    16653803.0, 1880361.0, 10960616.0, 8533493.0, 3062596.0, 8710556.0, 7349940.0, 6258241.0,
    3772886.0, 3769171.0, 3798172.0, 8675211.0, 12450088.0, 3874808.0, 9961438.0, 366607.0,
    15675153.0, 9132554.0, 7151469.0, 3571407.0, 2607881.0, 12013382.0, 4155038.0, 6285869.0,
    7677882.0, 13102053.0, 15825725.0, 473591.0, 9065106.0, 15363067.0, 6271263.0, 9264392.0,
    5636912.0, 4652155.0, 7056368.0, 13614112.0, 10155062.0, 1944035.0, 9527646.0, 15080200.0,
    6658437.0, 6231200.0, 6832269.0, 16767104.0, 5075751.0, 3212806.0, 1398474.0, 7579849.0,
    6349435.0, 12618859.0,
);

// Payne–Hanek for |x| >= 2^20 pi/2 (finite): |x| = sum_i tx_i 2^(e0 - 24 i) with 24-bit
// integers tx_i, so |x| 2/pi = sum_k C_k 2^(e0 - 24 (k + 1)), C_k = sum_{i+j=k} tx_i IPIO2[j]
// (exact, < 2^50). Terms of weight >= 8 are multiples of 8 and dropped; eight more terms are
// carried in 24-bit limbs (exact, down to ~2^-140, below the worst cancellation of a double,
// ~2^-61), then the fraction times pi/2 as a pair.
fn m_rem_pio2_large(x: f64) -> Reduced {
    var table = M_IPIO2;
    let ax = abs(x);
    let fr = m_frexp(ax);
    let e0 = fr.exp - 24;
    let z = fr.fract * 16777216.0;
    var tx: array<f64, 3>;
    tx[0] = floor(z);
    let z1 = (z - tx[0]) * 16777216.0;
    tx[1] = floor(z1);
    tx[2] = (z1 - tx[1]) * 16777216.0;
    // The first k whose weight 2^(e0 - 24 (k + 1)) is at most 4.
    let k_lo = max(0, (e0 - 2 + 23) / 24 - 1);
    var limbs: array<f64, 8>;
    var carry: f64 = 0.0;
    for (var t = 7; t >= 0; t--) {
        let k = k_lo + t;
        var c = carry;
        for (var i = 0; i < 3; i++) {
            let j = k - i;
            if (j >= 0 && j < 66) {
                c += tx[i] * table[j];
            }
        }
        if (t == 0) {
            limbs[0] = c;
        } else {
            carry = floor(c * 5.9604644775390625e-08);
            limbs[t] = c - carry * 16777216.0;
        }
    }
    let w0 = e0 - 24 * (k_lo + 1);
    // The top term mod 8 (w0 in [-27, 2]) and its integer part, then the next limb, whose
    // top bits have weights up to 2 where w0 > 0, and its integer part: every step exact
    // (v - n < 1 with its lowest bit at 2^w0, the limb's at 2^(w0 - 24): 53 bits at most).
    var v = ldexp(limbs[0], w0);
    v -= 8.0 * floor(v * 0.125);
    var n = floor(v);
    var a = (v - n) + ldexp(limbs[1], w0 - 24);
    let n1 = floor(a);
    n += n1;
    a -= n1;
    let b = ldexp(limbs[2], w0 - 48) + ldexp(limbs[3], w0 - 72);
    let c = ldexp(limbs[4], w0 - 96) + (ldexp(limbs[5], w0 - 120)
        + (ldexp(limbs[6], w0 - 144) + ldexp(limbs[7], w0 - 168)));
    if (a >= 0.5) {
        a -= 1.0;
        n += 1.0;
    }
    // f = a + b + c as a pair (a's bits lie above b's, b's above c's).
    let f_hi = m_opaque(a + b);
    let f_lo = (b - (f_hi - a)) + c;
    let hi = m_opaque(f_hi + f_lo);
    let lo = f_lo - (hi - f_hi);
    // (hi + lo) pi/2.
    let hp = m_two_prod(hi, M_PIO2_HI);
    let p = hp.x;
    let e = hp.y + (hi * M_PIO2_LO + lo * M_PIO2_HI);
    let y0 = m_opaque(p + e);
    let y1 = e - (y0 - p);
    let ni = i32(n);
    if (x < 0.0) {
        return Reduced(-ni, -y0, -y1);
    }
    return Reduced(ni, y0, y1);
}

// x mod pi/2 (fdlibm's e_rem_pio2.c): Cody–Waite with pi/2 in 33-bit parts, a second and
// third part only where the first cancels.
fn m_rem_pio2(x: f64) -> Reduced {
    if (abs(x) >= 1.6470993291652855e+06) {
        return m_rem_pio2_large(x);
    }
    let fn_ = round(x * 6.36619772367581382433e-01);
    var r = x - fn_ * 1.57079632673412561417e+00;
    var w = fn_ * 6.07710050650619224932e-11;
    var y0 = m_opaque(r - w);
    // fdlibm compares exponents (more than 16 and 49 bits lost); magnitudes do the same to
    // within a factor 2, which only takes the exact extra rounds a little more often.
    if (abs(y0) < abs(x) * 1.52587890625e-05) {
        let t = r;
        w = fn_ * 6.07710050630396597660e-11;
        r = m_opaque(t - w);
        w = fn_ * 2.02226624879595063154e-21 - ((t - r) - w);
        y0 = m_opaque(r - w);
        if (abs(y0) < abs(x) * 1.7763568394002505e-15) {
            let t2 = r;
            w = fn_ * 2.02226624871116645580e-21;
            r = m_opaque(t2 - w);
            w = fn_ * 8.47842766036889956997e-32 - ((t2 - r) - w);
            y0 = m_opaque(r - w);
        }
    }
    return Reduced(i32(fn_), y0, (r - y0) - w);
}

// sin(x + y) and cos(x + y) on |x| <= pi/4, y the tail (fdlibm's k_sin.c, k_cos.c).
fn m_ksin(x: f64, y: f64) -> f64 {
    let z = x * x;
    let w = z * z;
    let r = 8.33333333332248946124e-03 + z * (-1.98412698298579493134e-04
        + z * 2.75573137070700676789e-06) + z * w * (-2.50507602534068634195e-08
        + z * 1.58969099521155010221e-10);
    let v = z * x;
    return x - ((z * (0.5 * y - v * r) - y) - v * -1.66666666666666324348e-01);
}

fn m_kcos(x: f64, y: f64) -> f64 {
    let z = x * x;
    let w = z * z;
    let r = z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03
        + z * 2.48015872894767294178e-05)) + w * w * (-2.75573143513906633035e-07
        + z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11));
    let hz = 0.5 * z;
    let one_hz = m_opaque(1.0 - hz);
    return one_hz + (((1.0 - one_hz) - hz) + (z * r - x * y));
}

// (sin x, cos x).
fn m_sin_cos(x: f64) -> vec2<f64> {
    if (!m_is_finite(x)) {
        return vec2<f64>(m_nan(x), m_nan(x));
    }
    if (abs(x) <= M_PIO4) {
        if (abs(x) < 7.450580596923828e-09) {
            return vec2<f64>(x, 1.0);
        }
        return vec2<f64>(m_ksin(x, 0.0), m_kcos(x, 0.0));
    }
    let red = m_rem_pio2(x);
    let s = m_ksin(red.y0, red.y1);
    let c = m_kcos(red.y0, red.y1);
    switch (red.n & 3) {
        case 0: {
            return vec2<f64>(s, c);
        }
        case 1: {
            return vec2<f64>(c, -s);
        }
        case 2: {
            return vec2<f64>(-s, -c);
        }
        default: {
            return vec2<f64>(-c, s);
        }
    }
}

fn m_sin(x: f64) -> f64 {
    return m_sin_cos(x).x;
}

fn m_cos(x: f64) -> f64 {
    return m_sin_cos(x).y;
}

// tan(x + y) (odd: false) or -1 / tan(x + y) (odd: true) on |x| <= pi/4 (fdlibm's k_tan.c;
// the reciprocal refined by an exact residual instead of a split).
fn m_ktan(x_in: f64, y_in: f64, odd: bool) -> f64 {
    var x = x_in;
    var y = y_in;
    let big = abs(x) >= 0.6744;
    let neg = x < 0.0;
    if (big) {
        if (neg) {
            x = -x;
            y = -y;
        }
        x = (M_PIO4 - x) + (M_PIO4_LO - y);
        y = 0.0;
    }
    let z = x * x;
    let w = z * z;
    let r = 1.33333333333201242699e-01 + w * (2.18694882948595424599e-02
        + w * (3.59207910759131235356e-03 + w * (5.88041240820264096874e-04
        + w * (7.81794442939557092300e-05 + w * -1.85586374855275456654e-05))));
    let v = z * (5.39682539762260521377e-02 + w * (8.86323982359930005737e-03
        + w * (1.45620945432529025516e-03 + w * (2.46463134818469906812e-04
        + w * (7.14072491382608190305e-05 + w * 2.59073051863633712884e-05)))));
    let s = z * x;
    let rr = y + z * (s * (r + v) + y) + s * 3.33333333333334091986e-01;
    let ww = m_opaque(x + rr);
    if (big) {
        var sv: f64 = 1.0;
        if (odd) {
            sv = -1.0;
        }
        let out = sv - 2.0 * (x + (rr - ww * ww / (ww + sv)));
        if (neg) {
            return -out;
        }
        return out;
    }
    if (!odd) {
        return ww;
    }
    // -1 / (x + rr), x + rr = ww + vv exactly.
    let vv = rr - (ww - x);
    let a = m_opaque(-1.0 / ww);
    // 1 + a ww exactly (a ww is within an ulp of -1, so 1 + fl(a ww) is exact).
    let aw = m_two_prod(a, ww);
    let e = ((1.0 + aw.x) + aw.y) + a * vv;
    return a + a * e;
}

fn m_tan(x: f64) -> f64 {
    if (!m_is_finite(x)) {
        return m_nan(x);
    }
    if (abs(x) <= M_PIO4) {
        if (abs(x) < 7.450580596923828e-09) {
            return x;
        }
        return m_ktan(x, 0.0, false);
    }
    let red = m_rem_pio2(x);
    return m_ktan(red.y0, red.y1, (red.n & 1) == 1);
}

// ---- inverse trigonometric ----

fn m_atan(x_in: f64) -> f64 {
    var x = x_in;
    if (m_is_nan(x)) {
        return x;
    }
    let neg = x < 0.0;
    var ax = abs(x);
    if (ax >= 7.378697629483821e+19) {
        if (neg) {
            return -M_PIO2_HI - M_PIO2_LO;
        }
        return M_PIO2_HI + M_PIO2_LO;
    }
    if (ax < 3.725290298461914e-09) {
        return x;
    }
    var id = -1;
    var hi: f64 = 0.0;
    var lo: f64 = 0.0;
    if (ax >= 0.4375) {
        if (ax < 1.1875) {
            if (ax < 0.6875) {
                id = 0;
                ax = (2.0 * ax - 1.0) / (2.0 + ax);
                hi = 4.63647609000806093515e-01;
                lo = 2.26987774529616870924e-17;
            } else {
                id = 1;
                ax = (ax - 1.0) / (ax + 1.0);
                hi = 7.85398163397448278999e-01;
                lo = 3.06161699786838301793e-17;
            }
        } else if (ax < 2.4375) {
            id = 2;
            ax = (ax - 1.5) / (1.0 + 1.5 * ax);
            hi = 9.82793723247329054082e-01;
            lo = 1.39033110312309984516e-17;
        } else {
            id = 3;
            ax = -1.0 / ax;
            hi = 1.57079632679489655800e+00;
            lo = 6.12323399573676603587e-17;
        }
        x = ax;
    }
    let z = x * x;
    let w = z * z;
    let s1 = z * (3.33333333333329318027e-01 + w * (1.42857142725034663711e-01
        + w * (9.09088713343650656196e-02 + w * (6.66107313738753120669e-02
        + w * (4.97687799461593236017e-02 + w * 1.62858201153657823623e-02)))));
    let s2 = w * (-1.99999999998764832476e-01 + w * (-1.11111104054623557880e-01
        + w * (-7.69187620504482999495e-02 + w * (-5.83357013379057348645e-02
        + w * -3.65315727442169155270e-02))));
    if (id < 0) {
        return x - x * (s1 + s2);
    }
    let out = hi - ((x * (s1 + s2) - lo) - x);
    if (neg) {
        return -out;
    }
    return out;
}

// (asin(x) - x) / x^3 as fdlibm's rational R(x^2) (e_asin.c).
fn m_asin_r(z: f64) -> f64 {
    let p = z * (1.66666666666666657415e-01 + z * (-3.25565818622400915405e-01
        + z * (2.01212532134862925881e-01 + z * (-4.00555345006794114027e-02
        + z * (7.91534994289814532176e-04 + z * 3.47933107596021167570e-05)))));
    let q = 1.0 + z * (-2.40339491173441421878e+00 + z * (2.02094576023350569471e+00
        + z * (-6.88283971605453293030e-01 + z * 7.70381505559019352791e-02)));
    return p / q;
}

fn m_asin(x: f64) -> f64 {
    let ax = abs(x);
    if (m_is_nan(x)) {
        return x;
    }
    if (ax >= 1.0) {
        if (ax == 1.0) {
            return x * M_PIO2_HI + x * M_PIO2_LO;
        }
        return m_nan(x);
    }
    if (ax < 0.5) {
        if (ax < 1.4901161193847656e-08) {
            return x;
        }
        return x + x * m_asin_r(x * x);
    }
    let z = (1.0 - ax) * 0.5;
    let s = sqrt(z);
    let r = m_asin_r(z);
    var out: f64;
    if (ax >= 0.975) {
        out = M_PIO2_HI - (2.0 * (s + s * r) - M_PIO2_LO);
    } else {
        // s + c = sqrt(z) to twice the precision, c from the exact residual z - s^2.
        let ss = m_two_prod(s, s);
        let c = ((z - ss.x) - ss.y) / (2.0 * s);
        out = 0.5 * M_PIO2_HI - (2.0 * s * r - (M_PIO2_LO - 2.0 * c) - (0.5 * M_PIO2_HI - 2.0 * s));
    }
    if (x < 0.0) {
        return -out;
    }
    return out;
}

fn m_acos(x: f64) -> f64 {
    let ax = abs(x);
    if (m_is_nan(x)) {
        return x;
    }
    if (ax >= 1.0) {
        if (x == 1.0) {
            return 0.0;
        }
        if (x == -1.0) {
            return 2.0 * M_PIO2_HI + 2.0 * M_PIO2_LO;
        }
        return m_nan(x);
    }
    if (ax < 0.5) {
        if (ax < 6.938893903907228e-18) {
            return M_PIO2_HI + M_PIO2_LO;
        }
        return M_PIO2_HI - (x - (M_PIO2_LO - x * m_asin_r(x * x)));
    }
    if (x < 0.0) {
        let z = (1.0 + x) * 0.5;
        let s = sqrt(z);
        let w = m_asin_r(z) * s - M_PIO2_LO;
        return 2.0 * (M_PIO2_HI - (s + w));
    }
    let z = (1.0 - x) * 0.5;
    let s = sqrt(z);
    let ss = m_two_prod(s, s);
    let c = ((z - ss.x) - ss.y) / (2.0 * s);
    let w = m_asin_r(z) * s + c;
    return 2.0 * (s + w);
}

fn m_atan2(y: f64, x: f64) -> f64 {
    if (m_is_nan(x) || m_is_nan(y)) {
        return x + y;
    }
    if (x == 1.0) {
        return m_atan(y);
    }
    let y_neg = m_sign_bit(y);
    let x_neg = m_sign_bit(x);
    var out: f64;
    if (y == 0.0) {
        if (!x_neg) {
            return y;
        }
        out = M_PI;
    } else if (x == 0.0) {
        out = M_PIO2_HI;
    } else if (!m_is_finite(x)) {
        if (!m_is_finite(y)) {
            out = 0.25 * M_PI;
            if (x_neg) {
                out = 0.75 * M_PI;
            }
        } else {
            out = 0.0;
            if (x_neg) {
                out = M_PI;
            }
        }
    } else if (!m_is_finite(y)) {
        out = M_PIO2_HI;
    } else {
        let ex = m_frexp(x).exp;
        let ey = m_frexp(y).exp;
        if (ey - ex > 64) {
            out = M_PIO2_HI;
        } else {
            var z: f64 = 0.0;
            if (!(x_neg && ex - ey > 64)) {
                z = m_atan(abs(y / x));
            }
            out = z;
            if (x_neg) {
                out = M_PI - (z - M_PI_LO);
            }
        }
    }
    if (y_neg) {
        return -out;
    }
    return out;
}

// ---- hyperbolic ----

// exp(|x|) / 2 = exp(|x| - ln 2) for |x| >= 22, with one rounding (|x| - ln2_hi is exact:
// both are multiples of 2^-43 below 2^10), also past exp's own overflow.
fn m_half_exp(ax: f64) -> f64 {
    return m_exp_tail(ax - M_LN2_HI, -M_LN2_LO);
}

fn m_sinh(x: f64) -> f64 {
    if (!m_is_finite(x)) {
        return x;
    }
    let ax = abs(x);
    var h: f64 = 0.5;
    if (x < 0.0) {
        h = -0.5;
    }
    if (ax < 22.0) {
        if (ax < 3.725290298461914e-09) {
            return x;
        }
        let t = m_expm1(ax);
        if (ax < 1.0) {
            return h * (2.0 * t - t * t / (t + 1.0));
        }
        return h * (t + t / (t + 1.0));
    }
    return 2.0 * h * m_half_exp(ax);
}

fn m_cosh(x: f64) -> f64 {
    if (m_is_nan(x)) {
        return x;
    }
    let ax = abs(x);
    if (ax > M_MAX) {
        return ax;
    }
    if (ax < 0.34657359027997264) {
        let t = m_expm1(ax);
        if (ax < 1.3877787807814457e-17) {
            return 1.0;
        }
        let w = 1.0 + t;
        return 1.0 + (t * t) / (w + w);
    }
    if (ax < 22.0) {
        let t = m_exp(ax);
        return 0.5 * t + 0.5 / t;
    }
    return m_half_exp(ax);
}

fn m_tanh(x: f64) -> f64 {
    if (m_is_nan(x)) {
        return x;
    }
    let ax = abs(x);
    var z: f64;
    if (ax > 22.0) {
        z = 1.0;
    } else if (ax >= 1.0) {
        let t = m_expm1(2.0 * ax);
        z = 1.0 - 2.0 / (t + 2.0);
    } else if (ax < 5.551115123125783e-17) {
        return x;
    } else {
        let t = m_expm1(-2.0 * ax);
        z = -t / (t + 2.0);
    }
    if (x < 0.0) {
        return -z;
    }
    return z;
}

// ---- the rest of the system-file language ----

fn m_radians(x: f64) -> f64 {
    return x * (M_PI / 180.0);
}

fn m_degrees(x: f64) -> f64 {
    return x * (180.0 / M_PI);
}
