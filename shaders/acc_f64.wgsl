// Gram accumulator in native f64 (adapters with SHADER_F64). The product of two f32 values
// is exact in f64 (24 + 24 significant bits < 53), so only the sum rounds, at 2^-53.

alias Acc = f64;

@group(0) @binding(4) var<storage, read_write> partial: array<f64>;

fn acc_zero() -> Acc {
    return 0.0lf;
}

fn acc_add_prod(acc: Acc, a: f32, b: f32) -> Acc {
    return acc + f64(a) * f64(b);
}
