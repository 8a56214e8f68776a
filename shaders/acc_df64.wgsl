// Gram accumulator in emulated double precision for adapters without SHADER_F64 (GL,
// WebGPU, Metal; f32 rows, `Real = f32`): an unevaluated sum hi + lo of two f32 ("double-f32", 48 significant
// bits). Products are exact by Dekker's splitting (no reliance on a fused fma, which WGSL
// does not guarantee), sums by Knuth's two-sum; the pair is renormalised after each add.
// Error per add about 2^-47 relative to the running sum, against 2^-24 for plain f32.
//
// These identities only hold if the compiler evaluates each operation as written. Shader
// compilers may apply "inexact" algebra to non-precise float code (Mesa's NIR turns
// (a + b) - a into b, which zeroes every error term: measured on lavapipe, the sums came
// out no better than f32). `opaque` hides each intermediate behind an integer xor with a
// uniform zero the compiler cannot see through, so no such rewrite applies; fusing a
// multiply-add is harmless (every product here is exact).

fn opaque(x: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(x) ^ gp.zero);
}

alias Acc = vec2<f32>;

@group(0) @binding(4) var<storage, read_write> partial: array<vec2<f32>>;

fn acc_zero() -> Acc {
    return vec2<f32>(0.0, 0.0);
}

// s + e = a + b exactly.
fn two_sum(a: f32, b: f32) -> vec2<f32> {
    let s = opaque(a + b);
    let bb = opaque(s - a);
    return vec2<f32>(s, (a - opaque(s - bb)) + (b - bb));
}

// hi + lo = a with hi holding the top 12 significant bits (Veltkamp, 2^12 + 1).
fn split(a: f32) -> vec2<f32> {
    let t = opaque(4097.0 * a);
    let hi = opaque(t - opaque(t - a));
    return vec2<f32>(hi, a - hi);
}

// p + e = a * b exactly (Dekker).
fn two_prod(a: f32, b: f32) -> vec2<f32> {
    let p = opaque(a * b);
    let sa = split(a);
    let sb = split(b);
    let e = ((sa.x * sb.x - p) + sa.x * sb.y + sa.y * sb.x) + sa.y * sb.y;
    return vec2<f32>(p, e);
}

fn acc_add_prod(acc: Acc, a: f32, b: f32) -> Acc {
    let p = two_prod(a, b);
    let s = two_sum(acc.x, p.x);
    let t = opaque(s.y + (acc.y + p.y));
    let hi = opaque(s.x + t);
    return vec2<f32>(hi, t - opaque(hi - s.x));
}
