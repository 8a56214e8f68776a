// Gram reduction over one chunk of rows: R = sum_n z_n z_n^T and Q = sum_n z'_n z_n^T
// (Q[i][j] = sum_n z'_i(n) z_j(n), as kde::gram_cpu), without the 1/N (the host divides).
//
// Workgroup (tile, group): the TILE x TILE output tile `tile` (row-major over the tiles of
// the m x m matrix) summed over the rows [group * rows_per_group, ...) of the chunk; each
// invocation owns one (i, j). Rows are staged through workgroup memory ROWS at a time.
// Products and sums use the accumulator `Acc` (acc_f64.wgsl: native f64; acc_df64.wgsl:
// emulated double-f32), never plain f32; the rows are `Real` (f64, or f32 at `--gpu-precision f32`/df64). The partials of every group are written to
// `partial[((group * 2 + {0: R, 1: Q}) * m + i) * m + j]` and summed in f64 on the host.
// `done[group * tiles + tile]` counts the staged rows the workgroup summed, which the host
// checks: some adapters cut long loops short (llvmpipe: 65,535 iterations per invocation).
// The row source (z_stored.wgsl or z_rbf.wgsl) defines
// `fn load_z(which: u32, row: u32, col: u32) -> Real` (which: 0 -> z, 1 -> z').

// GramParams and `gp`: gram_params.wgsl.

@group(0) @binding(5) var<storage, read_write> done: array<u32>;

var<workgroup> zi: array<Real, ROWS * TILE>;
var<workgroup> zj: array<Real, ROWS * TILE>;
var<workgroup> zfi: array<Real, ROWS * TILE>;

@compute @workgroup_size(TILE * TILE)
fn gram(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let ti = wid.x / gp.tiles_per_side;
    let tj = wid.x % gp.tiles_per_side;
    let li = lid / TILE;
    let lj = lid % TILE;
    let row0 = wid.y * gp.rows_per_group;
    let row_end = min(row0 + gp.rows_per_group, gp.n);
    var acc_r = acc_zero();
    var acc_q = acc_zero();
    var rows_done = 0u;
    for (var base = row0; base < row_end; base += ROWS) {
        for (var e = lid; e < ROWS * TILE; e += TILE * TILE) {
            let row = base + e / TILE;
            let ci = ti * TILE + e % TILE;
            let cj = tj * TILE + e % TILE;
            var a: Real = 0.0;
            var b: Real = 0.0;
            var c: Real = 0.0;
            if (row < row_end) {
                if (ci < gp.m) {
                    a = load_z(0u, row, ci);
                    c = load_z(1u, row, ci);
                }
                if (cj < gp.m) {
                    b = load_z(0u, row, cj);
                }
            }
            zi[e] = a;
            zfi[e] = c;
            zj[e] = b;
        }
        workgroupBarrier();
        for (var r = 0u; r < ROWS; r++) {
            let b = zj[r * TILE + lj];
            acc_r = acc_add_prod(acc_r, zi[r * TILE + li], b);
            acc_q = acc_add_prod(acc_q, zfi[r * TILE + li], b);
            rows_done += 1u;
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        done[wid.y * gp.tiles_per_side * gp.tiles_per_side + wid.x] = rows_done;
    }
    let i = ti * TILE + li;
    let j = tj * TILE + lj;
    if (i < gp.m && j < gp.m) {
        let mm = gp.m * gp.m;
        partial[(wid.y * 2u) * mm + i * gp.m + j] = acc_r;
        partial[(wid.y * 2u + 1u) * mm + i * gp.m + j] = acc_q;
    }
}
