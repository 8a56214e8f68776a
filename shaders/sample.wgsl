// Energy filter and deterministic, order-preserving compaction of one block of sample
// indices, in three passes over the walks of PER = 16 indices (halton.wgsl):
//   classify:    flag each point (0 reject, 1 accept, 2 undecided: within `band` of h_max),
//                pack a walk's 16 flags in one u32 (2 bits each, index j at bits 2j..2j+1),
//                and count the kept ones (flag != 0) per workgroup;
//   scan_groups: one workgroup turns the per-group counts into exclusive offsets and the total;
//   scatter:     each workgroup scans its walks' kept counts and writes the kept points at
//                offset + local rank, so the order is the index order, run after run.
// The passes move half a byte of flags per index between them; the sampler's and the energy
// work is done once, in classify (scatter walks the counters again only for `sp.states`).
// The host re-decides the undecided points exactly (f64, `System::in_region`).

@group(0) @binding(2) var<storage, read_write> flags: array<u32>;
@group(0) @binding(3) var<storage, read_write> group_counts: array<u32>;
@group(0) @binding(4) var<storage, read_write> total: array<u32>;
// Offset from sp.start in bits 0..29, the flag in bits 30..31.
@group(0) @binding(5) var<storage, read_write> out_kept: array<u32>;
@group(0) @binding(6) var<storage, read_write> out_state: array<Real>;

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

// Kept points among a walk's packed flags: the 2-bit fields that are not 0.
fn kept_in(word: u32) -> u32 {
    return countOneBits((word | (word >> 1u)) & 0x55555555u);
}

@compute @workgroup_size(WG)
fn classify(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let t = flat_index(wid, nwg, lid);
    var word = 0u;
    if (t < walk_count()) {
        let first = first_of_walk(t);
        var w = walk_at(first);
        for (var j = 0u; j < PER; j++) {
            if (in_block(t * PER + j)) {
                near_wrap = false;
                let h = energy(walk_point(w));
                let h_max = sample_real[0];
                let band = sample_real[1];
                var flag = 0u;
                if (near_wrap) {
                    flag = 2u;
                } else if (h < h_max - band) {
                    flag = 1u;
                } else if (!(h > h_max + band)) {
                    // Near the bound, or not a number: the host decides.
                    flag = 2u;
                }
                word |= flag << (2u * j);
            }
            if (j + 1u < PER) {
                w = walk_next(w);
            }
        }
        flags[t] = word;
    }
    let kept = workgroup_inclusive_scan(lid, kept_in(word));
    if (lid == WG - 1u) {
        group_counts[group_index(wid, nwg)] = kept;
    }
}

// One workgroup: exclusive scan of group_counts[0..groups] in place, total[0] = sum.
@compute @workgroup_size(WG)
fn scan_groups(@builtin(local_invocation_index) lid: u32) {
    let groups = (walk_count() + WG - 1u) / WG;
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
    let t = flat_index(wid, nwg, lid);
    var word = 0u;
    if (t < walk_count()) {
        word = flags[t];
    }
    let keep = kept_in(word);
    let rank = workgroup_inclusive_scan(lid, keep) - keep;
    if (keep == 0u) {
        return;
    }
    var at = group_counts[group_index(wid, nwg)] + rank;
    let first = first_of_walk(t);
    var w: Walk;
    if (sp.states != 0u) {
        w = walk_at(first);
    }
    for (var j = 0u; j < PER; j++) {
        let flag = (word >> (2u * j)) & 3u;
        if (flag != 0u) {
            let k = offset_of(t * PER + j);
            out_kept[at] = k | (flag << 30u);
            if (sp.states != 0u) {
                let x = walk_point(w);
                for (var c = 0u; c < DIM; c++) {
                    out_state[at * DIM + c] = x[c];
                }
            }
            at++;
        }
        if (sp.states != 0u && j + 1u < PER) {
            w = walk_next(w);
        }
    }
}
