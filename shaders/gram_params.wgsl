// The Gram kernels' parameters (gram.rs `GramParams`), shared by gram.wgsl, gram_reg.wgsl
// and fma_peak.wgsl (whose `n` is the iteration count); acc_df64.wgsl reads `gp.zero`.

struct GramParams {
    n: u32,
    m: u32,
    rows_per_group: u32,
    tiles_per_side: u32,
    // Always 0; an opaque operand for acc_df64.wgsl.
    zero: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> gp: GramParams;
