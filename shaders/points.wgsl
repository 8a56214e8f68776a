// Halton points scaled to the box, no filter: point generation on its own (benchmarks and
// the Halton-value test).

@group(0) @binding(2) var<storage, read_write> points: array<f32>;

@compute @workgroup_size(WG)
fn points_main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    if (k >= sp.n) {
        return;
    }
    let x = box_point(sp.start + k);
    for (var c = 0u; c < DIM; c++) {
        points[k * DIM + c] = x[c];
    }
}
