// Batched flow map in `Real`: one invocation per state. One dispatch advances every state `steps`
// flow steps (of `substeps` RK substeps each) from step `t0`, writing step t0 + t + 1 of
// state k at row (k * total_steps + t0 + t) of `xout`, and leaves the state in `xstate` for
// the next dispatch. `done[k]` counts the substeps actually taken: some adapters cap the
// iterations of a loop (llvmpipe stops loops after 65,535 iterations per invocation) and
// the host checks the count, so a cut-short loop is an error, not a wrong answer.
// With `n_input > 0` (the forced flow map F(x, u)) state k's input, `inputs[k * n_input ..]`,
// is held over every step.

struct FlowParams {
    n: u32,
    substeps: u32,
    locate: u32,
    steps: u32,
    t0: u32,
    total_steps: u32,
    n_input: u32,
    _pad: u32,
    // The substep dt / substeps, computed once on the host.
    h: Real,
}

@group(0) @binding(1) var<uniform> fp: FlowParams;
@group(0) @binding(2) var<storage, read_write> xstate: array<Real>;
@group(0) @binding(3) var<storage, read_write> xout: array<Real>;
@group(0) @binding(4) var<storage, read_write> done: array<u32>;
@group(0) @binding(5) var<storage, read> inputs: array<Real>;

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
        x[c] = xstate[k * DIM + c];
    }
    for (var i = 0u; i < min(fp.n_input, 4u); i++) {
        held_input[i] = inputs[k * fp.n_input + i];
    }
    let locate = fp.locate != 0u;
    var taken = 0u;
    for (var t = 0u; t < fp.steps; t++) {
        for (var s = 0u; s < fp.substeps; s++) {
            x = substep(x, fp.h, locate);
            taken += 1u;
        }
        let at = (k * fp.total_steps + fp.t0 + t) * DIM;
        for (var c = 0u; c < DIM; c++) {
            xout[at + c] = x[c];
        }
    }
    for (var c = 0u; c < DIM; c++) {
        xstate[k * DIM + c] = x[c];
    }
    done[k] += taken;
}
