// Energy filter and deterministic, order-preserving compaction of one block of Halton
// indices, in three passes:
//   classify:    flag each point (0 reject, 1 accept, 2 undecided: within `band` of h_max)
//                and count the kept ones (flag != 0) per workgroup;
//   scan_groups: one workgroup turns the per-group counts into exclusive offsets and the total;
//   scatter:     each workgroup scans its flags and writes its kept points at
//                offset + local rank, so the order is the index order, run after run.
// The host re-decides the undecided points exactly (f64, `System::in_region`).

@group(0) @binding(2) var<storage, read_write> flags: array<u32>;
@group(0) @binding(3) var<storage, read_write> group_counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> total: array<u32>;
@group(0) @binding(5) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(6) var<storage, read_write> out_flag: array<u32>;
@group(0) @binding(7) var<storage, read_write> out_state: array<f32>;

var<workgroup> scan: array<u32, WG>;

// Inclusive Hillis–Steele scan of `scan` across the workgroup; returns this invocation's value.
fn workgroup_inclusive_scan(lid: u32, value: u32) -> u32 {
    scan[lid] = value;
    workgroupBarrier();
    for (var offset = 1u; offset < WG; offset <<= 1u) {
        var add = 0u;
        if (lid >= offset) {
            add = scan[lid - offset];
        }
        workgroupBarrier();
        scan[lid] += add;
        workgroupBarrier();
    }
    return scan[lid];
}

fn group_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

@compute @workgroup_size(WG)
fn classify(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    var flag = 0u;
    if (k < sp.n) {
        let h = energy(box_point(sp.start + k));
        if (h < sp.h_max - sp.band) {
            flag = 1u;
        } else if (!(h > sp.h_max + sp.band)) {
            // Near the bound, or not a number: the host decides.
            flag = 2u;
        }
        flags[k] = flag;
    }
    let kept = workgroup_inclusive_scan(lid, select(0u, 1u, flag != 0u));
    if (lid == WG - 1u) {
        group_counts[group_index(wid, nwg)] = kept;
    }
}

// One workgroup: exclusive scan of group_counts[0..groups] in place, total[0] = sum.
@compute @workgroup_size(WG)
fn scan_groups(@builtin(local_invocation_index) lid: u32) {
    let groups = (sp.n + WG - 1u) / WG;
    let per = (groups + WG - 1u) / WG;
    let begin = min(lid * per, groups);
    let end = min(begin + per, groups);
    var sum = 0u;
    for (var g = begin; g < end; g++) {
        sum += group_counts[g];
    }
    let inclusive = workgroup_inclusive_scan(lid, sum);
    var running = inclusive - sum;
    for (var g = begin; g < end; g++) {
        let c = group_counts[g];
        group_counts[g] = running;
        running += c;
    }
    if (lid == WG - 1u) {
        total[0] = inclusive;
    }
}

@compute @workgroup_size(WG)
fn scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    var flag = 0u;
    if (k < sp.n) {
        flag = flags[k];
    }
    let keep = select(0u, 1u, flag != 0u);
    let rank = workgroup_inclusive_scan(lid, keep) - keep;
    if (keep == 1u) {
        let at = group_counts[group_index(wid, nwg)] + rank;
        out_index[at] = k;
        out_flag[at] = flag;
        let x = box_point(sp.start + k);
        for (var c = 0u; c < DIM; c++) {
            out_state[at * DIM + c] = x[c];
        }
    }
}
