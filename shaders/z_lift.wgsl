// Gram rows lifted in the shader, so Z is never stored: z = [x, part_1(x), part_2(x), ...],
// the state once and then each part's observables (one part, or a union's parts in order;
// src/dictionary.rs). The generated `load_z` (bkde::gpu::shader) sends column `col` to its
// part. `lift` starts with two entries per part, its count of observables and the index of
// its data in `lift` (small integers, exact in `Real`); the parts' data follow
// (z_rbf.wgsl, z_poly.wgsl, z_switch.wgsl).

@group(0) @binding(1) var<storage, read> x_in: array<Real>;
@group(0) @binding(2) var<storage, read> fx_in: array<Real>;
@group(0) @binding(3) var<storage, read> lift: array<Real>;

fn state_value(which: u32, row: u32, c: u32) -> Real {
    if (which == 0u) {
        return x_in[row * LIFT_DIM + c];
    }
    return fx_in[row * LIFT_DIM + c];
}
