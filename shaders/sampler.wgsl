// The randomised samplers of src/sampling/sampler.rs, a coordinate at a time from the
// point's 64-bit index: the same integer operations as the CPU's, so at f64 every value is
// the CPU's bit for bit (the f32 kernels round the last step, `u64_real`/`unit_bits`).
// Their tables (`PreparedSampler::device_words`) are one u32 array; each coordinate's
// offsets, bases and digit counts enter as literals (gpu::shader::sampler_walk).

@group(0) @binding(8) var<storage, read> sampler_u32: array<u32>;

// Halton with random digit permutations: digit k of the index through permutation k of
// the coordinate (the table from `table`, `b` entries per digit), N = sum pi_k(d_k)
// b^(K-1-k) as an exact integer, divided once by den = b^K.
fn scrambled_halton(index: U64, base: u32, table: u32, digits: u32, den: Real) -> Real {
    var i = index;
    var num = U64(0u, 0u);
    for (var k = 0u; k < digits; k++) {
        let dm = u64_divmod(i, base);
        num = u64_mul_add(num, base, sampler_u32[table + k * base + dm.r]);
        i = dm.q;
    }
    return u64_real(num) / den;
}

// Sobol coordinate c (direction numbers at 32 c, its seed at seeds + 2 c) of an index
// below 2^32, with Owen's nested scrambling: bit k flipped by a hash of the seed and the
// point's k leading bits, then 21 random tail bits from a hash of all 32.
fn sobol_owen(index: u32, c: u32, seeds: u32) -> Real {
    var x = 0u;
    var i = index;
    var k = 0u;
    while (i != 0u) {
        if ((i & 1u) == 1u) {
            x ^= sampler_u32[32u * c + k];
        }
        i >>= 1u;
        k++;
    }
    let s = U64(sampler_u32[seeds + 2u * c], sampler_u32[seeds + 2u * c + 1u]);
    var flips = 0u;
    for (var b = 0u; b < 32u; b++) {
        var prefix = 0u;
        if (b > 0u) {
            prefix = x >> (32u - b);
        }
        let key = u64_mul(U64((prefix << 6u) | b, prefix >> 26u), GOLDEN);
        flips |= (mix64(s ^ key).y >> 31u) << (31u - b);
    }
    let tail = mix64(s ^ mix64(U64(32u, 0u) ^ mix64(u64_add(U64(x, 0u), GOLDEN)))).y >> 11u;
    return unit_bits(x ^ flips, tail);
}

// Plain Monte Carlo: coordinate c of the point is a hash of (seed, index, c); the seed's
// word and each coordinate's inner hash are tabulated ([a, c_0, c_1, ...], two words each).
fn random_unit(index: U64, c: u32) -> Real {
    let a = U64(sampler_u32[0], sampler_u32[1]);
    let cj = U64(sampler_u32[2u + 2u * c], sampler_u32[3u + 2u * c]);
    let h = mix64(a ^ mix64(index ^ cj));
    return unit_bits(h.y, h.x >> 11u);
}

// The Cranley-Patterson shift of a value in [0, 1): v + s modulo 1. Within WRAP_MARGIN of
// the wrap the kernel's value may fall on the other side of it than the CPU's (at f32: 0
// against 1, a jump by the box's width), so it raises `near_wrap` and classify leaves the
// point to the host.
fn shifted(v: Real, s: Real) -> Real {
    let x = v + s;
    if (abs(x - 1.0) <= WRAP_MARGIN) {
        near_wrap = true;
    }
    if (x >= 1.0) {
        return x - 1.0;
    }
    return x;
}
