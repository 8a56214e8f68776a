// The adapter's multiply-add peak through an accumulator (acc_f32 / acc_f64 / acc_df64):
// each invocation runs CHAINS independent chains acc = acc + a * b for gp.n iterations,
// in `Real` operands (f32, or f64 for the f64 path's rate), the operand made opaque per
// iteration (plus a uniform zero) so that no compiler can
// hoist the product out of the loop, as the Gram kernel's products cannot be. The sums are
// written to `partial` so that nothing is dead code. `bkde bench` (fma_peak_*) divides the
// Gram kernels' rates by it.

// GramParams and `gp`: gram_params.wgsl.

const CHAINS: u32 = 8u;

@compute @workgroup_size(WG)
fn peak(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let k = flat_index(wid, nwg, lid);
    let a0 = 1.0 + Real(k % 7u) * 1e-3;
    let b = 0.5 + Real(lid) * 1e-4;
    var acc: array<Acc, CHAINS>;
    for (var c = 0u; c < CHAINS; c++) {
        acc[c] = acc_zero();
    }
    for (var i = 0u; i < gp.n; i++) {
        // + 0 from a uniform the compiler cannot see: a0 exactly, but not hoistable.
        let a = a0 + Real(i & gp.zero);
        for (var c = 0u; c < CHAINS; c++) {
            acc[c] = acc_add_prod(acc[c], a, b + Real(c));
        }
    }
    var total = acc[0];
    for (var c = 1u; c < CHAINS; c++) {
        total += acc[c];
    }
    partial[k] = total;
}
