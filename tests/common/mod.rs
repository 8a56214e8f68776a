//! Test helpers shared by the integration tests.
#![allow(dead_code)]

use bkde::system::{Interval, Mode, System};

/// `ẋ = L x` with `L = [[0, 1], [-w2, -b]]`: a damped linear oscillator with a known flow.
#[derive(Debug, Clone)]
pub struct LinearOscillator {
    pub w2: f64,
    pub b: f64,
    pub dt: f64,
    pub bounds: [Interval; 2],
}

impl LinearOscillator {
    pub fn new() -> Self {
        Self {
            w2: 4.0,
            b: 0.3,
            dt: 0.1,
            bounds: [Interval::new(-1.0, 1.0), Interval::new(-2.0, 2.0)],
        }
    }

    pub fn matrix(&self) -> [[f64; 2]; 2] {
        [[0.0, 1.0], [-self.w2, -self.b]]
    }
}

impl System for LinearOscillator {
    fn name(&self) -> &'static str {
        "linear"
    }
    fn state_names(&self) -> &'static [&'static str] {
        &["q", "p"]
    }
    fn dt(&self) -> f64 {
        self.dt
    }
    fn default_substeps(&self) -> usize {
        1
    }
    fn h_max(&self) -> f64 {
        f64::INFINITY
    }
    fn bounds(&self) -> &[Interval] {
        &self.bounds
    }
    fn energy(&self, x: &[f64]) -> f64 {
        0.5 * (x[1] * x[1] + self.w2 * x[0] * x[0])
    }
    fn rhs(&self, x: &[f64], _mode: Mode, dx: &mut [f64]) {
        dx[0] = x[1];
        dx[1] = -self.w2 * x[0] - self.b * x[1];
    }
    fn params(&self) -> serde_json::Value {
        serde_json::json!({ "w2": self.w2, "b": self.b })
    }
}

/// Largest absolute difference of two equally long slices.
pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The GPU context every GPU test shares (one per test binary), or `None` with a message
/// when this machine has no adapter: GPU tests skip there instead of failing.
pub fn gpu() -> Option<&'static std::sync::Arc<bkde::backend::gpu::GpuContext>> {
    use std::sync::{Arc, OnceLock};
    static CTX: OnceLock<Option<Arc<bkde::backend::gpu::GpuContext>>> = OnceLock::new();
    let ctx = CTX.get_or_init(
        || match bkde::backend::gpu::GpuContext::new(&Default::default()) {
            Ok(ctx) => {
                eprintln!("GPU tests run on {}", ctx.summary());
                Some(Arc::new(ctx))
            }
            Err(e) => {
                // CI has lavapipe and sets BKDE_REQUIRE_GPU, so a skip there is a failure.
                if std::env::var_os("BKDE_REQUIRE_GPU").is_some() {
                    panic!("BKDE_REQUIRE_GPU is set but there is no GPU adapter: {e}");
                }
                skip_message(&format!("skipping GPU tests: {e}"));
                None
            }
        },
    );
    ctx.as_ref()
}

/// A GPU context whose kernels run at `precision` (one per test binary and precision), or
/// `None` where there is no adapter or it lacks the precision (f64 without `SHADER_F64`).
pub fn gpu_at(
    precision: bkde::backend::gpu::GpuPrecision,
) -> Option<&'static std::sync::Arc<bkde::backend::gpu::GpuContext>> {
    use bkde::backend::gpu::GpuPrecision;
    use std::sync::{Arc, OnceLock};
    type Slot = OnceLock<Option<Arc<bkde::backend::gpu::GpuContext>>>;
    static SLOTS: [Slot; 4] = [const { OnceLock::new() }; 4];
    let at = match precision {
        GpuPrecision::Auto => 0,
        GpuPrecision::F64 => 1,
        GpuPrecision::Df64 => 2,
        GpuPrecision::F32 => 3,
    };
    SLOTS[at]
        .get_or_init(|| {
            gpu()?;
            bkde::backend::gpu::GpuContext::new(&bkde::backend::gpu::GpuOptions {
                precision,
                ..Default::default()
            })
            .ok()
            .map(Arc::new)
        })
        .as_ref()
}

/// The contexts of every kernel precision the adapter offers: f64 (with `SHADER_F64`), f32
/// and df64 (f32 kernels, double-f32 Gram sums); empty without an adapter.
pub fn gpus() -> Vec<&'static std::sync::Arc<bkde::backend::gpu::GpuContext>> {
    use bkde::backend::gpu::GpuPrecision;
    [GpuPrecision::F64, GpuPrecision::F32, GpuPrecision::Df64]
        .into_iter()
        .filter_map(gpu_at)
        .collect()
}

/// One context per kernel scalar type (f64 where the adapter has it, f32): for kernels
/// that the df64 precision runs in f32 as f32 does (points, sampling, the flow map).
pub fn gpu_reals() -> Vec<&'static std::sync::Arc<bkde::backend::gpu::GpuContext>> {
    use bkde::backend::gpu::GpuPrecision;
    [GpuPrecision::F64, GpuPrecision::F32]
        .into_iter()
        .filter_map(gpu_at)
        .collect()
}

/// Like [`gpu`], but a context of its own with other options.
pub fn gpu_with(opts: bkde::backend::gpu::GpuOptions) -> Option<bkde::backend::gpu::GpuContext> {
    match bkde::backend::gpu::GpuContext::new(&opts) {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            if std::env::var_os("BKDE_REQUIRE_GPU").is_some() {
                panic!("BKDE_REQUIRE_GPU is set but there is no GPU adapter: {e}");
            }
            skip_message(&format!("skipping GPU test: {e}"));
            None
        }
    }
}

/// Writes past the test harness's output capture, so a skip is seen in `cargo test` output.
pub fn skip_message(text: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{text}");
}

/// Monomials `z(x) = [x, x², ..., x^degree]` of a scalar state: invariant under `x -> a x`,
/// whose Koopman matrix on them is exactly `diag(a, a², ..., a^degree)`. Their Gram
/// matrix on an interval away from 0 is as ill-conditioned as a Hilbert matrix.
#[derive(Debug, Clone, Copy)]
pub struct Monomials {
    pub degree: usize,
}

impl bkde::Observables for Monomials {
    fn state_dim(&self) -> usize {
        1
    }
    fn dim(&self) -> usize {
        self.degree
    }
    fn lift(&self, x: &[f64], z: &mut [f64]) {
        let mut p = 1.0;
        for zk in z.iter_mut() {
            p *= x[0];
            *zk = p;
        }
    }
    fn describe(&self) -> serde_json::Value {
        serde_json::json!({ "kind": "monomials", "degree": self.degree })
    }
}

/// `n` scalar states evenly spread over `[lo, hi]` by the base-2 van der Corput sequence,
/// and their images under `x -> a x`.
pub fn scaled_pairs(n: usize, lo: f64, hi: f64, a: f64) -> (Vec<f64>, Vec<f64>) {
    let x: Vec<f64> = (0..n as u64)
        .map(|i| lo + (hi - lo) * bkde::sampling::qmc::radical_inverse(i, 2))
        .collect();
    let fx = x.iter().map(|v| a * v).collect();
    (x, fx)
}

/// `n` exact pairs of the linear system with inputs `x' = A x + B u`: states in
/// `[-half, half]^d` and inputs in `[-0.5, 0.5]^p`, deterministic and well spread
/// (fractional parts of multiples of irrational steps).
pub fn linear_input_pairs(
    a: &nalgebra::DMatrix<f64>,
    b: &nalgebra::DMatrix<f64>,
    n: usize,
    half: f64,
) -> bkde::control::InputPairs {
    let (d, p) = (a.nrows(), b.ncols());
    let x: Vec<f64> = (0..n * d)
        .map(|k| (((k as f64) * 0.7548777).fract() - 0.5) * 2.0 * half)
        .collect();
    let u: Vec<f64> = (0..n * p)
        .map(|k| ((k as f64) * 0.5698403).fract() - 0.5)
        .collect();
    let mut fx = Vec::with_capacity(n * d);
    for k in 0..n {
        let xk = nalgebra::DVector::from_column_slice(&x[k * d..(k + 1) * d]);
        let uk = nalgebra::DVector::from_column_slice(&u[k * p..(k + 1) * p]);
        fx.extend((a * xk + b * uk).iter());
    }
    bkde::control::InputPairs {
        d,
        p,
        x,
        u,
        fx,
        indices: (0..n as u64).collect(),
        raw_count: n as u64,
    }
}
