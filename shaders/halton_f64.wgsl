// The digit counter of halton.wgsl in f64: every value is the CPU's radical inverse
// (src/qmc.rs) bit for bit, N / b^K with N and b^K exact integers (below 2^37 for the
// first eight bases and indices below 2^32, so exact in f64) and one correctly rounded
// division. The counter is the index itself; each point costs its K digit steps.

fn radical_inverse(index: u32, base: u32) -> f64 {
    let b = f64(base);
    var i = index;
    var num = 0.0lf;
    var den = 1.0lf;
    while (i > 0u) {
        num = num * b + f64(i % base);
        den *= b;
        i /= base;
    }
    return num / den;
}

struct Digits {
    index: u32,
}

fn digits_at(index: u32, base: u32) -> Digits {
    return Digits(index);
}

fn digits_value(c: Digits, base: u32) -> f64 {
    return radical_inverse(c.index, base);
}

fn digits_next(c: Digits, base: u32) -> Digits {
    return Digits(c.index + 1u);
}
