// Sampler points (src/sampling/qmc.rs, src/sampling/sampler.rs) scaled to the system's
// box, in `Real`, at 64-bit indices (u64.wgsl).
// PER (indices per invocation) is generated from gpu::shader::HALTON_PER; the walk
// functions, with the first primes (qmc::PRIMES) as literal bases, by
// gpu::shader::halton_walk; the digit counter `Digits` (digits_at, digits_next,
// digits_value) by halton_f32.wgsl or halton_f64.wgsl.
//
// WIDE (generated, gpu::shader::sampler_parts) is true in the kernels of blocks that reach
// past 2^32: only they carry the Halton counters' 64-bit paths, which slow the 32-bit
// walks by x1.5 (f64) to x2 (f32) on lavapipe where they are merely present.
//
// Each invocation walks PER consecutive indices with a digit counter per coordinate. The
// walks start at multiples of PER (a power of two), so the base-2 counters of a workgroup
// carry together.

struct SampleParams {
    // First index of this block (64-bit: below 2^53) and the block length (at most 2^24).
    start_lo: u32,
    start_hi: u32,
    n: u32,
    // 1: the scatter pass also writes the states of the kept points.
    states: u32,
}

@group(0) @binding(1) var<uniform> sp: SampleParams;
// [h_max, band, lo[DIM], width[DIM], shift[DIM]]: points with |H - h_max| <= band are
// marked undecided and decided on the host in f64; shift is the sampler's random shift
// (read only by the walks of shifted samplers).
@group(0) @binding(7) var<storage, read> sample_real: array<Real>;

// Raised by a shifted sampler's point whose wrap the kernel's precision cannot decide
// (sampler.wgsl `shifted`): classify marks it undecided.
var<private> near_wrap: bool;

// The walk of one invocation, a counter per coordinate: `Walk`, `walk_at`, `walk_next` and
// `walk_point` are generated for the dimension and the sampler (gpu::shader::halton_walk,
// gpu::shader::sampler_walk), unrolled over the coordinates with each base a literal.

// Invocations of a block: walk `t` covers the positions t PER + 0..PER, position p being
// index first_of_walk(0) + p, the first walk starting at or below the block's start.
fn walk_count() -> u32 {
    return (sp.start_lo % PER + sp.n + PER - 1u) / PER;
}

fn block_start() -> U64 {
    return U64(sp.start_lo, sp.start_hi);
}

// The first index of walk t (PER divides 2^32, so rounding the low word down is exact).
fn first_of_walk(t: u32) -> U64 {
    return u64_add32(U64(sp.start_lo - sp.start_lo % PER, sp.start_hi), t * PER);
}

// Whether position p of the walks is in the block, and its offset from the block's start.
fn in_block(p: u32) -> bool {
    let s0 = sp.start_lo % PER;
    return p >= s0 && p - s0 < sp.n;
}

fn offset_of(p: u32) -> u32 {
    return p - sp.start_lo % PER;
}
