// Halton points (src/qmc.rs) scaled to the system's box (src/sampling.rs), in `Real`.
// PER (indices per invocation) is generated from gpu::shader::HALTON_PER; the walk
// functions, with the first primes (qmc::PRIMES) as literal bases, by
// gpu::shader::halton_walk; the digit counter `Digits` (digits_at, digits_next,
// digits_value) by halton_f32.wgsl or halton_f64.wgsl.
//
// Each invocation walks PER consecutive indices with a digit counter per coordinate. The
// walks start at multiples of PER (a power of two), so the base-2 counters of a workgroup
// carry together.

struct SampleParams {
    // First Halton index of this block and the block length (indices below 2^32).
    start: u32,
    n: u32,
    // 1: the scatter pass also writes the states of the kept points.
    states: u32,
    _pad: u32,
}

@group(0) @binding(1) var<uniform> sp: SampleParams;
// [h_max, band, lo[DIM], width[DIM]]: points with |H - h_max| <= band are marked
// undecided and decided on the host in f64.
@group(0) @binding(7) var<storage, read> sample_real: array<Real>;

// The walk of one invocation, a counter per coordinate: `Walk`, `walk_at`, `walk_next` and
// `walk_point` are generated for the dimension (gpu::shader::halton_walk), unrolled over
// the coordinates with each base a literal.

// Invocations of a block: walk `t` covers indices first_of_walk(t) + 0..PER, the first
// walk starting at or below sp.start.
fn walk_count() -> u32 {
    return (sp.start % PER + sp.n + PER - 1u) / PER;
}

fn first_of_walk(t: u32) -> u32 {
    return sp.start - sp.start % PER + t * PER;
}

// Whether index (of a walk below walk_count()) is in the block: no u32 overflow, as the
// last index start + n - 1 is below 2^32 and PER divides 2^32.
fn in_block(index: u32) -> bool {
    return index >= sp.start && index - sp.start < sp.n;
}
