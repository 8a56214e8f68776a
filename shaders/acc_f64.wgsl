// Gram accumulator in native f64 (adapters with SHADER_F64). With f64 rows (`Real = f64`)
// products and sums round as the CPU's f64 sums do; with f32 rows the product of two f32
// values is exact in f64 (24 + 24 significant bits < 53), so only the sum rounds.

alias Acc = f64;

@group(0) @binding(4) var<storage, read_write> partial: array<f64>;

fn acc_zero() -> Acc {
    return 0.0lf;
}

fn acc_add_prod(acc: Acc, a: Real, b: Real) -> Acc {
    return acc + f64(a) * f64(b);
}
