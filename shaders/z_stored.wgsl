// Gram rows from stored lifted states: z and z' as row-major n x m `Real` arrays (any
// observables, the neural encoder's included).

@group(0) @binding(1) var<storage, read> z_in: array<Real>;
@group(0) @binding(2) var<storage, read> zf_in: array<Real>;

fn load_z(which: u32, row: u32, col: u32) -> Real {
    if (which == 0u) {
        return z_in[row * gp.m + col];
    }
    return zf_in[row * gp.m + col];
}
