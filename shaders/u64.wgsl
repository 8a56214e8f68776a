// 64-bit unsigned integers as two u32 words (x the low word, y the high one): WGSL has no
// u64. They carry the sample indices past 2^32 and the randomised samplers' hashes
// (src/sampling/sampler.rs: SplitMix64's finaliser, wrapping products), bit for bit.
alias U64 = vec2<u32>;

fn u64_add32(a: U64, b: u32) -> U64 {
    let lo = a.x + b;
    return U64(lo, a.y + select(0u, 1u, lo < b));
}

fn u64_add(a: U64, b: U64) -> U64 {
    let lo = a.x + b.x;
    return U64(lo, a.y + b.y + select(0u, 1u, lo < b.x));
}

fn u64_is_zero(a: U64) -> bool {
    return a.x == 0u && a.y == 0u;
}

// The full 64-bit product of two u32, from 16-bit halves.
fn mul32_wide(a: u32, b: u32) -> U64 {
    let a0 = a & 0xffffu;
    let a1 = a >> 16u;
    let b0 = b & 0xffffu;
    let b1 = b >> 16u;
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let mid = (p00 >> 16u) + (p01 & 0xffffu) + (p10 & 0xffffu);
    return U64((p00 & 0xffffu) | (mid << 16u), a1 * b1 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u));
}

// The low 64 bits of a * b (Rust's wrapping_mul).
fn u64_mul(a: U64, b: U64) -> U64 {
    let p = mul32_wide(a.x, b.x);
    return U64(p.x, p.y + a.x * b.y + a.y * b.x);
}

// a >> s for 0 < s < 32.
fn u64_shr(a: U64, s: u32) -> U64 {
    return U64((a.x >> s) | (a.y << (32u - s)), a.y >> s);
}

// SplitMix64's finaliser (sampler.rs `mix64`).
fn mix64(z_in: U64) -> U64 {
    var z = z_in;
    z = u64_mul(z ^ u64_shr(z, 30u), U64(0x1ce4e5b9u, 0xbf58476du));
    z = u64_mul(z ^ u64_shr(z, 27u), U64(0x133111ebu, 0x94d049bbu));
    return z ^ u64_shr(z, 31u);
}

// SplitMix64's increment (sampler.rs `GOLDEN`).
const GOLDEN: U64 = U64(0x7f4a7c15u, 0x9e3779b9u);

struct DivMod {
    q: U64,
    r: u32,
}

// a / b and a % b for a divisor below 2^16 (the prime bases), by long division in 16-bit
// digits: every partial dividend stays below b 2^16.
fn u64_divmod(a: U64, b: u32) -> DivMod {
    let qh = a.y / b;
    let t1 = ((a.y % b) << 16u) | (a.x >> 16u);
    let t0 = ((t1 % b) << 16u) | (a.x & 0xffffu);
    return DivMod(U64(((t1 / b) << 16u) | (t0 / b), qh), t0 % b);
}

// a * b + c for b below 2^16 (wrapping).
fn u64_mul_add(a: U64, b: u32, c: u32) -> U64 {
    return u64_add32(u64_mul(a, U64(b, 0u)), c);
}
