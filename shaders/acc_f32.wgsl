// Plain f32 accumulator: only for the FMA-peak kernel (fma_peak.wgsl), never for a Gram sum
// (gram.rs says why).

alias Acc = f32;

@group(0) @binding(4) var<storage, read_write> partial: array<f32>;

fn acc_zero() -> Acc {
    return 0.0;
}

fn acc_add_prod(acc: Acc, a: f32, b: f32) -> Acc {
    return acc + a * b;
}
