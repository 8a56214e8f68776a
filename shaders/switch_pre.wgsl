// The drift pass before a Gram kernel with switch observables (bkde::gpu::gram): one
// invocation per row of x_in and of fx_in drifts its state once and writes the row's
// switch values or integrals to `switch_r` (the layout z_switch.wgsl reads), so the Gram
// kernel does not drift a row again for every column. `pp.base`: the switch part's data
// in `lift` (z_switch.wgsl's layout).

struct PreParams {
    n: u32,
    base: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> pp: PreParams;
@group(0) @binding(7) var<storage, read_write> switch_r: array<Real>;

@compute @workgroup_size(64)
fn switch_pre(@builtin(global_invocation_id) gid: vec3<u32>) {
    let index = gid.x;
    if (index >= 2u * pp.n) {
        return;
    }
    let which = index / pp.n;
    let row = index % pp.n;
    var x: State;
    for (var c = 0u; c < DIM; c++) {
        x[c] = state_value(which, row, c);
    }
    let base = pp.base;
    let n_taus = u32(lift[base]);
    if (lift[base + 3u] > 0.5) {
        // The integrals: the moments of the stretch's interpolant, one segment at a time.
        let out = index * 2u * N_SWITCH;
        var prev: array<Real, N_SWITCH>;
        var m0: array<Real, N_SWITCH>;
        var m1: array<Real, N_SWITCH>;
        let last = Real(n_taus - 1u);
        for (var t = 0u; t < n_taus; t++) {
            let drifted = switch_drift(x, lift[base + 4u + t], true);
            for (var i = 0u; i < N_SWITCH; i++) {
                let s = switch_value(drifted, i);
                if (t > 0u) {
                    let u0 = Real(t - 1u) / last;
                    let u1 = Real(t) / last;
                    m0[i] += hinge_moment(u0, u1, prev[i], s, 0u);
                    m1[i] += hinge_moment(u0, u1, prev[i], s, 1u);
                }
                prev[i] = s;
            }
        }
        for (var i = 0u; i < N_SWITCH; i++) {
            switch_r[out + i] = m0[i];
            switch_r[out + N_SWITCH + i] = m1[i];
        }
    } else {
        let out = index * n_taus * N_SWITCH;
        for (var t = 0u; t < n_taus; t++) {
            let drifted = switch_drift(x, lift[base + 4u + t], false);
            for (var i = 0u; i < N_SWITCH; i++) {
                switch_r[out + t * N_SWITCH + i] = max(switch_value(drifted, i), 0.0);
            }
        }
    }
}
