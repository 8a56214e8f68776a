// The digit counter of halton.wgsl in f64: every value is the CPU's radical inverse
// (src/sampling/qmc.rs) bit for bit, N / b^K with N and b^K integers rounded to f64 once
// each and one correctly rounded division. Below 2^32 both are below 2^37 for the first
// eight bases, so exact in f64 and summed there; past 2^32 they are 64-bit integers
// (u64.wgsl), each converted as the CPU's `as f64` converts. The counter is the index
// itself; each point costs its K digit steps.

// The shift's wrap at f64 is the CPU's own operation (sampler.wgsl `shifted`).
const WRAP_MARGIN: f64 = 0.0lf;

// The correctly rounded f64 of a 64-bit integer: the high word's part is exact, so the one
// addition rounds once.
fn u64_real(a: U64) -> f64 {
    return f64(a.y) * 4294967296.0lf + f64(a.x);
}

// (hi 2^21 + lo) 2^-53 for lo below 2^21: the randomised samplers' 53-bit values, exact.
// One product of the exact integer, so that a driver fusing it into the shift's addition
// (an fma) still rounds that sum once, as the CPU does.
fn unit_bits(hi: u32, lo: u32) -> f64 {
    return (f64(hi) * 2097152.0lf + f64(lo)) * 1.1102230246251565e-16lf;
}

fn radical_inverse(index: U64, base: u32) -> f64 {
    if (!WIDE || index.y == 0u) {
        let b = f64(base);
        var i = index.x;
        var num = 0.0lf;
        var den = 1.0lf;
        while (i > 0u) {
            num = num * b + f64(i % base);
            den *= b;
            i /= base;
        }
        return num / den;
    }
    var i = index;
    var num = U64(0u, 0u);
    var den = U64(1u, 0u);
    while (!u64_is_zero(i)) {
        let dm = u64_divmod(i, base);
        num = u64_mul_add(num, base, dm.r);
        den = u64_mul_add(den, base, 0u);
        i = dm.q;
    }
    return u64_real(num) / u64_real(den);
}

struct Digits {
    index: U64,
}

fn digits_at(index: U64, base: u32) -> Digits {
    return Digits(index);
}

fn digits_value(c: Digits, base: u32) -> f64 {
    return radical_inverse(c.index, base);
}

fn digits_next(c: Digits, base: u32) -> Digits {
    return Digits(u64_add32(c.index, 1u));
}
