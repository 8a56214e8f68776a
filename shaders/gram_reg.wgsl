// Register-tiled Gram reduction: the sums of gram.wgsl (same bindings, same partials
// layout, same `done` counts), with each invocation owning a REG x REG block of outputs.
//
// Workgroup (tile, group): the OT x OT output tile `tile` (OT = RT * REG; RT x RT
// invocations) over the rows [group * rows_per_group, ...). Invocation (li, lj) owns
// rows i = ti * OT + li + ki * RT and columns j = tj * OT + lj + kj * RT (ki, kj < REG):
// strided, so that neighbouring invocations read neighbouring words of the staged rows.
// Per staged row it reads 3 REG values from workgroup memory for 2 REG^2 products (the
// one-output kernel: 3 reads for 2), which is what bounds a Gram kernel on a real GPU.
// R is symmetric: tiles below the diagonal (ti > tj) skip R and write zeros there; the host
// mirrors R from the tiles above (`GramLayout::Register`). Q is computed on every tile.

// GramParams and `gp`: gram_params.wgsl.

@group(0) @binding(5) var<storage, read_write> done: array<u32>;

// RT, REG, RROWS come from the generated header (bkde::gpu::shader).
const OT: u32 = RT * REG;

var<workgroup> zi: array<Real, RROWS * OT>;
var<workgroup> zj: array<Real, RROWS * OT>;
var<workgroup> zfi: array<Real, RROWS * OT>;

@compute @workgroup_size(RT * RT)
fn gram(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let ti = wid.x / gp.tiles_per_side;
    let tj = wid.x % gp.tiles_per_side;
    let do_r = ti <= tj;
    let li = lid / RT;
    let lj = lid % RT;
    let row0 = wid.y * gp.rows_per_group;
    let row_end = min(row0 + gp.rows_per_group, gp.n);
    var acc_r: array<Acc, REG * REG>;
    var acc_q: array<Acc, REG * REG>;
    for (var k = 0u; k < REG * REG; k++) {
        acc_r[k] = acc_zero();
        acc_q[k] = acc_zero();
    }
    var rows_done = 0u;
    for (var base = row0; base < row_end; base += RROWS) {
        for (var e = lid; e < RROWS * OT; e += RT * RT) {
            let row = base + e / OT;
            let ci = ti * OT + e % OT;
            let cj = tj * OT + e % OT;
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
        for (var r = 0u; r < RROWS; r++) {
            let at = r * OT;
            var a: array<Real, REG>;
            var c: array<Real, REG>;
            var b: array<Real, REG>;
            for (var k = 0u; k < REG; k++) {
                a[k] = zi[at + li + k * RT];
                c[k] = zfi[at + li + k * RT];
                b[k] = zj[at + lj + k * RT];
            }
            for (var ki = 0u; ki < REG; ki++) {
                for (var kj = 0u; kj < REG; kj++) {
                    acc_q[ki * REG + kj] = acc_add_prod(acc_q[ki * REG + kj], c[ki], b[kj]);
                }
            }
            if (do_r) {
                for (var ki = 0u; ki < REG; ki++) {
                    for (var kj = 0u; kj < REG; kj++) {
                        acc_r[ki * REG + kj] = acc_add_prod(acc_r[ki * REG + kj], a[ki], b[kj]);
                    }
                }
            }
            rows_done += 1u;
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        done[wid.y * gp.tiles_per_side * gp.tiles_per_side + wid.x] = rows_done;
    }
    let mm = gp.m * gp.m;
    for (var ki = 0u; ki < REG; ki++) {
        let i = ti * OT + li + ki * RT;
        for (var kj = 0u; kj < REG; kj++) {
            let j = tj * OT + lj + kj * RT;
            if (i < gp.m && j < gp.m) {
                partial[(wid.y * 2u) * mm + i * gp.m + j] = acc_r[ki * REG + kj];
                partial[(wid.y * 2u + 1u) * mm + i * gp.m + j] = acc_q[ki * REG + kj];
            }
        }
    }
}
