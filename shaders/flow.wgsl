// Batched flow map: one invocation per state, `steps` flow steps of `substeps` RK substeps
// each. Input: n states; output: n x steps states (step t of state k at (k * steps + t)).

struct FlowParams {
    n: u32,
    substeps: u32,
    h: f32,
    locate: u32,
    steps: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(1) var<uniform> fp: FlowParams;
@group(0) @binding(2) var<storage, read> xin: array<f32>;
@group(0) @binding(3) var<storage, read_write> xout: array<f32>;

@compute @workgroup_size(WG)
fn flow(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    if (k >= fp.n) {
        return;
    }
    var x: State;
    for (var c = 0u; c < DIM; c++) {
        x[c] = xin[k * DIM + c];
    }
    let locate = fp.locate != 0u;
    for (var t = 0u; t < fp.steps; t++) {
        for (var s = 0u; s < fp.substeps; s++) {
            x = substep(x, fp.h, locate);
        }
        let at = (k * fp.steps + t) * DIM;
        for (var c = 0u; c < DIM; c++) {
            xout[at + c] = x[c];
        }
    }
}
