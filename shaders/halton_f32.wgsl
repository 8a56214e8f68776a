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

// A base-b digit counter: the index's four lowest digits d, the Horner partials above them
// (t.x is the value of digits 1.., t.w = phi_b(q) that of digits 4..), and q = index / b^4.
// Its value (d.x + t.x) / b is radical_inverse(index, b) bit for bit: the same divisions
// on the same operands (a leading zero digit adds an exact 0 / b).
struct Digits {
    d: vec4<u32>,
    t: vec4<f32>,
    q: u32,
}

fn digits_at(index: u32, base: u32) -> Digits {
    var c: Digits;
    var i = index;
    c.d.x = i % base;
    i /= base;
    c.d.y = i % base;
    i /= base;
    c.d.z = i % base;
    i /= base;
    c.d.w = i % base;
    c.q = i / base;
    let b = f32(base);
    c.t.w = radical_inverse(c.q, base);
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
                    c.q += 1u;
                    c.t.w = radical_inverse(c.q, base);
                }
                c.t.z = (f32(c.d.w) + c.t.w) / b;
            }
            c.t.y = (f32(c.d.z) + c.t.z) / b;
        }
        c.t.x = (f32(c.d.y) + c.t.y) / b;
    }
    return c;
}

