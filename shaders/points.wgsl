// Sampler points scaled to the box, no filter: point generation on its own (benchmarks and
// the Halton-value test). Invocation t writes the points of its walk that are in the block.

@group(0) @binding(2) var<storage, read_write> points: array<Real>;

@compute @workgroup_size(WG)
fn points_main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = flat_index(wid, nwg, lid);
    if (t >= walk_count()) {
        return;
    }
    let first = first_of_walk(t);
    var w = walk_at(first);
    for (var j = 0u; j < PER; j++) {
        let p = t * PER + j;
        if (in_block(p)) {
            let x = walk_point(w);
            let k = offset_of(p);
            for (var c = 0u; c < DIM; c++) {
                points[k * DIM + c] = x[c];
            }
        }
        if (j + 1u < PER) {
            w = walk_next(w);
        }
    }
}

// Every point from scratch (its own full radical inverses, as the first point of a walk):
// what the walk must equal bit for bit (a test), and the bench's kernel without the walk.
@compute @workgroup_size(WG)
fn points_direct(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    if (k >= sp.n) {
        return;
    }
    let x = walk_point(walk_at(u64_add32(block_start(), k)));
    for (var c = 0u; c < DIM; c++) {
        points[k * DIM + c] = x[c];
    }
}
