// The digit counter of halton.wgsl in f32 (`--gpu-precision f32` and df64): a walk's
// first index costs one full radical inverse per coordinate, every later one an add, a
// compare and one divide in (b-1)/b of the steps (the GPU form of the CPU's
// incremental `RadicalCounter`).
//
// phi_b(i) = sum_k d_k b^-(k+1), evaluated by Horner from the last digit, so each step is
// one correctly rounded add and divide (error about one ulp, against the CPU's exact value).
// The digits are read from the top with p = b^k (b^(K-1) <= i < 2^32 fits), so no array
// is needed (a private array indexed at run time lives in slow local memory on GPUs).
fn radical_inverse(index: u32, base: u32) -> f32 {
    var p = 1u;
    var q = index;
    while (q >= base) {
        q /= base;
        p *= base;
    }
    let b = f32(base);
    var r = 0.0;
    loop {
        r = (f32((index / p) % base) + r) / b;
        if (p == 1u) {
            break;
        }
        p /= base;
    }
    return r;
}

// radical_inverse of a 64-bit q (a counter's q = index / b^4, below 2^49): with D = b^k the
// largest power of b below 2^16, q = Q1 D^2 + Q0 in two long divisions (u64_divmod), so
// Q1 < 2^32 and Q0 < D^2 < 2^32 has 2k digits; Horner over Q1's digits, then on over Q0's
// 2k digits from the top (its leading zeros included): the same divisions as over q's
// digit string. One radical_inverse call whatever the width: each inlined copy of its
// loops costs lavapipe seconds of compilation per kernel.
fn radical_inverse_wide(q: U64, base: u32) -> f32 {
    var head = q.x;
    var low = 0u;
    var p = 1u;
    if (WIDE && q.y != 0u) {
        var d = base;
        while (d * base < 65536u) {
            d *= base;
        }
        let lo = u64_divmod(q, d);
        let hi = u64_divmod(lo.q, d);
        head = hi.q.x;
        low = hi.r * d + lo.r;
        p = d * d;
    }
    var r = radical_inverse(head, base);
    let b = f32(base);
    while (p > 1u) {
        p /= base;
        r = (f32((low / p) % base) + r) / b;
    }
    return r;
}

// The shift's wrap at f32 (sampler.wgsl `shifted`): the value's own error (a few ulp of 1,
// 2^-22) and the shift's rounding (2^-25), with room.
const WRAP_MARGIN: f32 = 1e-6;

// A 64-bit integer in f32, rounded twice (the f32 kernels' points are the CPU's within a
// tolerance, not bit for bit).
fn u64_real(a: U64) -> f32 {
    return f32(a.y) * 4294967296.0 + f32(a.x);
}

// (hi 2^21 + lo) 2^-53 to f32: the top 24 bits, truncated (rounding could reach 1.0).
fn unit_bits(hi: u32, lo: u32) -> f32 {
    return f32(hi >> 8u) * 5.960464477539063e-08;
}

// A base-b digit counter: the index's four lowest digits d, the Horner partials above them
// (t.x is the value of digits 1.., t.w = phi_b(q) that of digits 4..), and q = index / b^4.
// Its value (d.x + t.x) / b is radical_inverse(index, b) bit for bit: the same divisions
// on the same operands (a leading zero digit adds an exact 0 / b).
struct Digits {
    d: vec4<u32>,
    t: vec4<f32>,
    q: U64,
}

fn digits_at(index: U64, base: u32) -> Digits {
    var c: Digits;
    if (WIDE && index.y != 0u) {
        var dm = u64_divmod(index, base);
        c.d.x = dm.r;
        dm = u64_divmod(dm.q, base);
        c.d.y = dm.r;
        dm = u64_divmod(dm.q, base);
        c.d.z = dm.r;
        dm = u64_divmod(dm.q, base);
        c.d.w = dm.r;
        c.q = dm.q;
    } else {
        var i = index.x;
        c.d.x = i % base;
        i /= base;
        c.d.y = i % base;
        i /= base;
        c.d.z = i % base;
        i /= base;
        c.d.w = i % base;
        c.q = U64(i / base, 0u);
    }
    let b = f32(base);
    c.t.w = radical_inverse_wide(c.q, base);
    c.t.z = (f32(c.d.w) + c.t.w) / b;
    c.t.y = (f32(c.d.z) + c.t.z) / b;
    c.t.x = (f32(c.d.y) + c.t.y) / b;
    return c;
}

fn digits_value(c: Digits, base: u32) -> f32 {
    return (f32(c.d.x) + c.t.x) / f32(base);
}

// The counter of index + 1: the carry goes as deep as it must, and each partial it passed
// is recomputed; past the fourth digit, phi_b(q + 1) in full (once in b^4 steps).
fn digits_next(c_in: Digits, base: u32) -> Digits {
    var c = c_in;
    let b = f32(base);
    c.d.x += 1u;
    if (c.d.x == base) {
        c.d.x = 0u;
        c.d.y += 1u;
        if (c.d.y == base) {
            c.d.y = 0u;
            c.d.z += 1u;
            if (c.d.z == base) {
                c.d.z = 0u;
                c.d.w += 1u;
                if (c.d.w == base) {
                    c.d.w = 0u;
                    c.q = u64_add32(c.q, 1u);
                    c.t.w = radical_inverse_wide(c.q, base);
                }
                c.t.z = (f32(c.d.w) + c.t.w) / b;
            }
            c.t.y = (f32(c.d.z) + c.t.z) / b;
        }
        c.t.x = (f32(c.d.y) + c.t.y) / b;
    }
    return c;
}

