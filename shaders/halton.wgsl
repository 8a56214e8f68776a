// Halton points (src/qmc.rs) scaled to the system's box (src/sampling.rs), in f32.
// HALTON_BASES (the first primes) is generated from qmc::PRIMES.

struct SampleParams {
    // First Halton index of this block and the block length (indices below 2^32).
    start: u32,
    n: u32,
    h_max: f32,
    // Points with |H - h_max| <= band are marked undecided; the host decides them in f64.
    band: f32,
    lo: array<vec4<f32>, 2>,
    width: array<vec4<f32>, 2>,
}

@group(0) @binding(1) var<uniform> sp: SampleParams;

// phi_b(i) = sum_k d_k b^-(k+1), evaluated by Horner from the last digit, so each step is
// one correctly rounded add and divide (error about one ulp, against the CPU's exact value).
fn radical_inverse(index: u32, base: u32) -> f32 {
    var digits: array<u32, 32>;
    var count = 0u;
    var q = index;
    while (q > 0u) {
        digits[count] = q % base;
        q /= base;
        count++;
    }
    var r = 0.0;
    let b = f32(base);
    for (var k = count; k > 0u; k--) {
        r = (f32(digits[k - 1u]) + r) / b;
    }
    return r;
}

fn box_point(index: u32) -> State {
    var x: State;
    for (var c = 0u; c < DIM; c++) {
        x[c] = sp.lo[c / 4u][c % 4u] + sp.width[c / 4u][c % 4u] * radical_inverse(index, HALTON_BASES[c]);
    }
    return x;
}
