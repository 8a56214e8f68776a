//! The f64 GPU path gives the CPU's model: end-to-end `edmd` through the GPU's sampling,
//! flow map, lifts and reductions (kernels in f64) against the CPU path on the same
//! configuration, for the models the f32 kernels could not make: the pendulum's
//! trigonometric-Legendre dictionary of degree 17 (at the f64 floor), EDMD-RBF100, cable3's
//! Legendre 2 + switch integrals 9 × 3, and every shipped system file. And the precision
//! choice itself: `auto` picks f64 where the adapter has it, an f64 request on an adapter
//! without it is a clear error.
//!
//! What "the CPU's model" means here, measured on lavapipe. Where a system's right-hand side
//! is polynomial (cable3, Duffing, Van der Pol) every operation is the CPU's, in the CPU's
//! order, and A is the CPU's bit for bit. Where it calls sin or cos (the pendulum, the
//! double pendulum, the cart-pole), m_sin and m_cos are within an ulp of glibc's and differ
//! from it in its last bit for ~2 % of arguments (tests/gpu_math.rs): A then differs by
//! 6e-16 to 6e-13 relative (Frobenius), by how much each dictionary's solve amplifies a
//! last-bit change of the pairs. `A_TOL` = 1e-12 is the goal and holds for all of
//! them. The validation MAE is a rollout's difference from the truth, so it follows A and
//! the truth: at the f64 floor (the degree-17 pendulum model, MAE ~1e-14) it is rounding
//! itself and is compared absolutely, to `FLOOR_TOL` = 1e-13 (the measured difference is
//! 1.6e-14); elsewhere to `MAE_TOL` = 1e-5 relative (measured: 1.2e-6 for the pendulum's
//! RBF100 at step 100, 3.6e-9 for the chaotic double pendulum, 0 where A is bitwise).

mod common;

use bkde::backend::gpu::{GpuPrecision, Precision};
use bkde::experiment::edmd::{self, EdmdConfig, EdmdRun};
use bkde::experiment::Env;
use bkde::experiment::{DictionaryKind, DictionarySpec, RbfSpec};
use bkde::observables::polynomial::PolynomialSpec;
use bkde::sampling::SampleRequest;
use bkde::Cpu;

const A_TOL: f64 = 1e-12;
const FLOOR_TOL: f64 = 1e-13;
const MAE_TOL: f64 = 1e-5;

fn rel_frobenius(a: &nalgebra::DMatrix<f64>, b: &nalgebra::DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm()
}

/// The re-encoded rollout's mean absolute error of each state at step `t`.
fn mae(run: &EdmdRun, t: usize) -> Vec<f64> {
    run.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t].clone()
}

/// How closely a model must agree: A to `a` (relative, Frobenius), the MAE to `mae`
/// relative or, at the f64 floor, to `FLOOR_TOL` absolute.
struct Tol {
    a: f64,
    mae: Option<f64>,
}

const EXACT: Tol = Tol {
    a: A_TOL,
    mae: Some(MAE_TOL),
};

const FLOOR: Tol = Tol {
    a: A_TOL,
    mae: None,
};

/// Runs `config` on the f64 GPU path and on the CPU; checks that both chose the same pairs,
/// that A agrees to `tol.a`, and the MAE at steps 1, 10 and the last to `tol.mae`.
fn same_model(name: &str, config: &EdmdConfig, tol: Tol) {
    let Some(ctx) = common::gpu_at(GpuPrecision::F64) else {
        return;
    };
    if ctx.precision() != Precision::F64 {
        return;
    }
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let g = edmd::run(config, &Env::new(&gpu)).unwrap();
    let c = edmd::run(config, &Env::new(&Cpu)).unwrap();
    assert_eq!(g.precision, Precision::F64, "{name}");
    assert_eq!(g.n_samples, c.n_samples, "{name}: the accepted sets differ");
    assert_eq!(g.model.a.shape(), c.model.a.shape(), "{name}");
    let da = rel_frobenius(&g.model.a, &c.model.a);
    let last = c
        .method
        .stats(bkde::fit::eval::Rollout::Reencode)
        .mean
        .len()
        - 1;
    let mut worst = 0.0f64;
    let mut bad = Vec::new();
    for t in [1, 10, last] {
        for (a, b) in mae(&g, t).iter().zip(mae(&c, t)) {
            let d = match tol.mae {
                Some(_) => (a - b).abs() / b,
                None => (a - b).abs(),
            };
            worst = worst.max(d);
            if d > tol.mae.unwrap_or(FLOOR_TOL) {
                bad.push(format!("step {t}: MAE {a:e} vs {b:e}"));
            }
        }
    }
    eprintln!(
        "{name}: {} pairs, {} observables; A {da:.2e} relative; MAE {worst:.2e} {}; \
         CPU MAE at step {last}: {:?}",
        c.n_samples,
        c.model.a.nrows(),
        if tol.mae.is_some() {
            "relative"
        } else {
            "absolute"
        },
        mae(&c, last)
    );
    assert!(da <= tol.a, "{name}: A differs by {da:e}");
    assert!(bad.is_empty(), "{name}: {}", bad.join("; "));
}

/// The pendulum with the trigonometric-Legendre dictionary of degree 17 (172 observables,
/// θ an angle, rcond 0) on the paper's 51,558 pairs: the f64 floor (MAE ~1e-14), which the
/// f32 kernels missed by 10^7 (2.9e-7 at step 101).
#[test]
fn the_degree_17_pendulum_model_on_the_gpu_is_the_cpus() {
    let mut config = EdmdConfig::new(bkde::SystemKind::Pendulum);
    config.dictionary =
        DictionarySpec::Polynomial(PolynomialSpec::legendre(17).with_angles(&[0]).unwrap());
    config.kde.rcond = Some(0.0);
    same_model("pendulum, trigonometric Legendre 17", &config, FLOOR);
}

/// The paper's EDMD-RBF100 on the pendulum, and on cable3 Legendre 2 with the switch
/// integrals at 9 times, degree 3 (532 observables; the switch observables lifted in the
/// Gram shader along RK4-drifted states).
#[test]
fn rbf100_and_cable3_switch_models_on_the_gpu_are_the_cpus() {
    let config = EdmdConfig::new(bkde::SystemKind::Pendulum);
    same_model("pendulum, EDMD-RBF100", &config, EXACT);
    let mut config = EdmdConfig::new(bkde::SystemKind::Cable3);
    config.samples = SampleRequest::Raw(200_000);
    config.dictionary = DictionarySpec::of_kind(
        DictionaryKind::LegendreSwitch,
        RbfSpec::halton(1),
        PolynomialSpec::legendre(2),
    );
    config
        .dictionary
        .set_switch(bkde::observables::switching::SwitchSpec {
            times: 9,
            degree: 3,
            form: bkde::observables::switching::SwitchForm::Integrals,
        });
    config.steps = Some(50);
    same_model(
        "cable3, Legendre 2 + switch integrals 9 x 3",
        &config,
        EXACT,
    );
    // Through the Gram solver too, on a smaller set (switch degree 1, 70 observables, 2,729
    // pairs: the in-shader lift of 532 observables costs minutes on lavapipe): the switch
    // lift in the shader and its f64 sums, in the GPU's order. Those sums are the CPU's to
    // ~1e-15 (tests/gpu.rs), but the normal equations square cond(Z), so A follows them only
    // to ~cond(Z)^2 eps; measured on lavapipe: A 1.9e-8 relative, MAE 7.2e-9.
    config.samples = SampleRequest::Raw(50_000);
    config
        .dictionary
        .set_switch(bkde::observables::switching::SwitchSpec {
            times: 9,
            degree: 1,
            form: bkde::observables::switching::SwitchForm::Integrals,
        });
    config.kde = bkde::kde::KdeOptions::new(bkde::kde::Solver::Gram);
    same_model(
        "cable3, Legendre 2 + switch integrals 9 x 1, Gram solver",
        &config,
        Tol {
            a: 1e-6,
            mae: Some(1e-5),
        },
    );
}

/// Every shipped system file, its generated WGSL piece in f64, with the default dictionary
/// (100 RBFs) on 20,000 raw samples.
#[test]
fn every_shipped_system_file_on_the_gpu_gives_the_cpus_model() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("systems");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 6, "{files:?}");
    for file in files {
        let mut config = EdmdConfig::new(bkde::system::SystemSpec::File(file.clone()));
        config.samples = SampleRequest::Raw(20_000);
        config.steps = Some(50);
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        same_model(&name, &config, EXACT);
    }
}

/// `auto` is f64 on an adapter with `SHADER_F64` (lavapipe), df64 on one without.
#[test]
fn auto_picks_f64_where_the_adapter_has_it() {
    let Some(ctx) = common::gpu_at(GpuPrecision::Auto) else {
        return;
    };
    let want = if ctx.summary().shader_f64 {
        Precision::F64
    } else {
        Precision::Df64
    };
    assert_eq!(ctx.precision(), want, "{}", ctx.summary());
    assert!(
        ctx.summary()
            .to_string()
            .contains(&format!("kernels in {}", want.real().wgsl())),
        "{}",
        ctx.summary()
    );
}

/// An f64 request on an adapter without `SHADER_F64` is an error that names the adapter
/// and the alternatives, of the kind a caller matches to fall back; where the adapter has
/// it, the request is granted.
#[test]
fn an_f64_request_without_shader_f64_is_a_clear_error() {
    let err = Precision::resolve(GpuPrecision::F64, false, "Apple M2 (Metal)").unwrap_err();
    assert!(matches!(err, bkde::Error::Unsupported { .. }), "{err:?}");
    let e = err.to_string();
    for part in [
        "SHADER_F64",
        "Apple M2 (Metal)",
        "df64",
        "f32",
        "--device cpu",
    ] {
        assert!(e.contains(part), "{part}: {e}");
    }
    assert_eq!(
        Precision::resolve(GpuPrecision::F64, true, "x").unwrap(),
        Precision::F64
    );
    assert_eq!(
        Precision::resolve(GpuPrecision::Auto, false, "x").unwrap(),
        Precision::Df64
    );
    assert_eq!(
        Precision::resolve(GpuPrecision::F32, true, "x").unwrap(),
        Precision::F32
    );
}
