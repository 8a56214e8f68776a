// Gram rows from stored lifted states: z and z' as row-major n x m f32 arrays (any
// observables, the neural encoder's included).

@group(0) @binding(1) var<storage, read> z_in: array<f32>;
@group(0) @binding(2) var<storage, read> zf_in: array<f32>;

fn load_z(which: u32, row: u32, col: u32) -> f32 {
    if (which == 0u) {
        return z_in[row * gp.m + col];
    }
    return zf_in[row * gp.m + col];
}
