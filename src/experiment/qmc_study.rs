//! The error-versus-N study of the samplers (`bkde qmc-study`): how fast each point set's
//! averages converge, and whether QMC reaches the paper's `1/N`.
//!
//! Three kinds of case, each at `N = 2^k` points up to `max_n`, `R` replicates of every
//! randomised sampler:
//!
//! 1. **Box integrals with exact values**: `∫ Π 3 u_j² du = 1` (a polynomial) and
//!    `∫ Π (π/2) sin(π u_j) du = 1` (a trigonometric product) over the unit cube in 2, 4,
//!    6 and 10 dimensions: the smooth-integrand rate.
//! 2. **Means over an energy region** (what the Gram matrices are): the mean of the
//!    box-normalised `u_0²` (`u_0` the first state scaled to `[-1, 1]`) over the accepted
//!    points of the pendulum (2-D), the double pendulum (4-D), cable3 (6-D) and a chain of
//!    five coupled oscillators (10-D), `N` raw indices. Its exact value is not known: the
//!    reference is the mean of 4 scrambled-Sobol replicates at `16 max_n` raw indices (its
//!    standard error reported). The region's indicator is discontinuous, so the rate is
//!    expected below the smooth one.
//! 3. **`A` itself**: EDMD with 100 Gaussian RBFs on the pendulum, a fixed cut-off
//!    (`rcond = 1e-12`: the default cut-off grows with N and would move the model), the
//!    relative error `‖A_N − A_ref‖_F / ‖A_ref‖_F` against Sobol's `A` at `16 max_n`, and the
//!    model's validation MAE at steps 1, 10 and 100 against N.
//!
//! The error of a randomised sampler at N is the root mean square over its replicates of
//! (estimate − reference); the unscrambled Halton sequence has one estimate. The rate is
//! the least-squares slope of `log error` on `log N`, with a 95 % t-interval.

use serde::Serialize;

use super::edmd::{self, EdmdConfig};
use super::{DictionarySpec, Env, RbfSpec, Validation};
use crate::error::{Error, Result};
use crate::kde::KdeOptions;
use crate::sampling::{sample_with, SampleRequest, Sampler, SamplerKind};
use crate::system::file::FileSystem;
use crate::system::{System, SystemKind, SystemOptions, SystemSpec};

/// The 10-state system of the study: five unit masses on a line between fixed walls,
/// linked by springs with a quartic (FPU-β) term, lightly damped.
pub const CHAIN10: &str = r#"
name = "chain10"
description = "Five masses between two walls, FPU-beta springs (10 states)"
states = ["x1", "x2", "x3", "x4", "x5", "v1", "v2", "v3", "v4", "v5"]
dt = 0.05
substeps = 10
energy = "0.5 * (v1^2 + v2^2 + v3^2 + v4^2 + v5^2) + 0.5 * (d1^2 + d2^2 + d3^2 + d4^2 + d5^2 + d6^2) + 0.25 * beta * (d1^4 + d2^4 + d3^4 + d4^4 + d5^4 + d6^4)"
h_max = 0.5

[parameters]
beta = 1.0
damping = 0.02

# d_k: the extension of spring k (walls at 0), f_k its tension.
[define]
d1 = "x1"
d2 = "x2 - x1"
d3 = "x3 - x2"
d4 = "x4 - x3"
d5 = "x5 - x4"
d6 = "-x5"
f1 = "d1 + beta * d1^3"
f2 = "d2 + beta * d2^3"
f3 = "d3 + beta * d3^3"
f4 = "d4 + beta * d4^3"
f5 = "d5 + beta * d5^3"
f6 = "d6 + beta * d6^3"

[rhs]
x1 = "v1"
x2 = "v2"
x3 = "v3"
x4 = "v4"
x5 = "v5"
v1 = "f2 - f1 - damping * v1"
v2 = "f3 - f2 - damping * v2"
v3 = "f4 - f3 - damping * v3"
v4 = "f5 - f4 - damping * v4"
v5 = "f6 - f5 - damping * v5"

# The region's bounding box: the largest |x_i| with sum d_k^2 / 2 <= h_max (the springs on
# either side of mass i stretched evenly; the quartic terms only add energy), and
# |v_i| <= sqrt(2 h_max).
[box]
x1 = [-0.913, 0.913]
x2 = [-1.155, 1.155]
x3 = [-1.225, 1.225]
x4 = [-1.155, 1.155]
x5 = [-0.913, 0.913]
v1 = [-1.0, 1.0]
v2 = [-1.0, 1.0]
v3 = [-1.0, 1.0]
v4 = [-1.0, 1.0]
v5 = [-1.0, 1.0]
"#;

/// What the study measures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StudyConfig {
    /// The largest N (a power of two is used at or below it); the smallest is 2^8.
    pub max_n: u64,
    /// Replicates of each randomised sampler at each N.
    pub replicates: usize,
    /// The samplers compared.
    pub samplers: Vec<SamplerKind>,
    /// Run the study of `A` itself (part 3; the slowest part).
    pub fit: bool,
}

impl Default for StudyConfig {
    fn default() -> Self {
        Self {
            max_n: 1 << 20,
            replicates: 8,
            samplers: vec![
                SamplerKind::Random,
                SamplerKind::Halton,
                SamplerKind::ScrambledHalton,
                SamplerKind::Sobol,
            ],
            fit: true,
        }
    }
}

impl StudyConfig {
    /// Checks the values.
    pub fn check(&self) -> Result<()> {
        if self.max_n < 1 << 10 || self.max_n > 1 << 28 {
            return Err(Error::invalid("max_n", self.max_n, "2^10 to 2^28"));
        }
        if self.replicates < 2 {
            return Err(Error::invalid(
                "replicates",
                self.replicates,
                "at least 2 (the error of a randomised sampler is their spread)",
            ));
        }
        if self.samplers.is_empty() {
            return Err(Error::invalid("samplers", "none", "at least one"));
        }
        Ok(())
    }

    /// The sample counts `2^8, 2^10, …` up to `max_n`.
    pub fn sizes(&self) -> Vec<u64> {
        let top = 63 - self.max_n.leading_zeros();
        (8..=top).step_by(2).map(|k| 1u64 << k).collect()
    }
}

/// One measured point: a case, a sampler, N, the error.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StudyPoint {
    pub case: String,
    pub sampler: SamplerKind,
    pub n: u64,
    /// RMS error over the replicates (the one error of the unscrambled sequence).
    pub error: f64,
    /// The mean estimate.
    pub mean: f64,
}

/// The fitted rate of one case and sampler: `error ≈ C N^slope`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rate {
    pub case: String,
    pub sampler: SamplerKind,
    pub slope: f64,
    /// The 95 % t-interval's half width.
    pub ci95: f64,
    pub points: usize,
}

/// A case's reference value: exact, or estimated (with its standard error).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Reference {
    pub case: String,
    pub value: f64,
    /// 0 for an exact value.
    pub se: f64,
    pub how: String,
}

/// What the study found.
#[derive(Debug, Clone, Serialize)]
pub struct Study {
    pub config: StudyConfig,
    pub references: Vec<Reference>,
    pub points: Vec<StudyPoint>,
    pub rates: Vec<Rate>,
    pub seconds: f64,
}

/// The least-squares slope of `log y` on `log x` and its 95 % t half-width.
pub fn log_log_slope(x: &[f64], y: &[f64]) -> (f64, f64) {
    let pts: Vec<(f64, f64)> = x
        .iter()
        .zip(y)
        .filter(|(a, b)| **a > 0.0 && **b > 0.0 && b.is_finite())
        .map(|(a, b)| (a.ln(), b.ln()))
        .collect();
    let n = pts.len();
    if n < 2 {
        return (f64::NAN, f64::NAN);
    }
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n as f64;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n as f64;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let slope = sxy / sxx;
    if n < 3 {
        return (slope, f64::NAN);
    }
    let rss: f64 = pts
        .iter()
        .map(|p| (p.1 - my - slope * (p.0 - mx)).powi(2))
        .sum();
    let se = (rss / (n - 2) as f64 / sxx).sqrt();
    (slope, t975(n - 2) * se)
}

/// The 97.5 % quantile of Student's t with `dof` degrees of freedom (table to 30, then
/// the normal's).
fn t975(dof: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    T.get(dof.wrapping_sub(1)).copied().unwrap_or(1.960)
}

/// The seeds of sampler `kind`'s replicates (one for the unscrambled sequence).
fn seeds(kind: SamplerKind, replicates: usize) -> Vec<u64> {
    match kind {
        SamplerKind::Halton => vec![0],
        _ => (0..replicates as u64).collect(),
    }
}

/// RMS of `estimates − reference`.
fn rms_error(estimates: &[f64], reference: f64) -> f64 {
    (estimates
        .iter()
        .map(|e| (e - reference).powi(2))
        .sum::<f64>()
        / estimates.len() as f64)
        .sqrt()
}

/// Runs the study on `env` (progress per case).
pub fn run(config: &StudyConfig, env: &Env) -> Result<Study> {
    config.check()?;
    let t0 = std::time::Instant::now();
    let mut study = Study {
        config: config.clone(),
        references: Vec::new(),
        points: Vec::new(),
        rates: Vec::new(),
        seconds: 0.0,
    };
    box_integrals(config, env, &mut study)?;
    region_means(config, env, &mut study)?;
    if config.fit {
        koopman_matrices(config, env, &mut study)?;
    }
    study.rates = rates(&study.points);
    study.seconds = t0.elapsed().as_secs_f64();
    Ok(study)
}

/// Part 1: the exact box integrals.
fn box_integrals(config: &StudyConfig, env: &Env, study: &mut Study) -> Result<()> {
    type Integrand = fn(&[f64]) -> f64;
    let integrands: [(&str, Integrand); 2] = [
        ("poly", |u| u.iter().map(|x| 3.0 * x * x).product()),
        ("trig", |u| {
            u.iter()
                .map(|x| std::f64::consts::FRAC_PI_2 * (std::f64::consts::PI * x).sin())
                .product()
        }),
    ];
    for d in [2usize, 4, 6, 10] {
        for (name, f) in integrands {
            let case = format!("box {d}-D {name}");
            env.progress.begin(&case, None);
            study.references.push(Reference {
                case: case.clone(),
                value: 1.0,
                se: 0.0,
                how: "exact".into(),
            });
            for &kind in &config.samplers {
                for &n in &config.sizes() {
                    let estimates = seeds(kind, config.replicates)
                        .into_iter()
                        .map(|seed| {
                            let pts = Sampler::new(kind, seed).prepare(d)?.points(0, n as usize)?;
                            Ok(pts.chunks(d).map(f).sum::<f64>() / n as f64)
                        })
                        .collect::<Result<Vec<f64>>>()?;
                    study.points.push(point(&case, kind, n, &estimates, 1.0));
                }
            }
            env.progress.finish();
        }
    }
    Ok(())
}

fn point(case: &str, kind: SamplerKind, n: u64, estimates: &[f64], reference: f64) -> StudyPoint {
    StudyPoint {
        case: case.to_string(),
        sampler: kind,
        n,
        error: rms_error(estimates, reference),
        mean: estimates.iter().sum::<f64>() / estimates.len() as f64,
    }
}

/// The study's systems of part 2, with their names.
fn region_systems() -> Result<Vec<(String, Box<dyn System>)>> {
    let file =
        |name: &str| crate::system::file::shipped(name).map(|s| Box::new(s) as Box<dyn System>);
    Ok(vec![
        (
            "pendulum".to_string(),
            SystemKind::Pendulum.build(SystemOptions::default())?,
        ),
        ("double pendulum".to_string(), file("double_pendulum.toml")?),
        (
            "cable3".to_string(),
            SystemKind::Cable3.build(SystemOptions::default())?,
        ),
        (
            "chain10".to_string(),
            Box::new(FileSystem::parse(
                std::path::Path::new("chain10.toml"),
                CHAIN10,
                SystemOptions::default(),
            )?),
        ),
    ])
}

/// The mean of the box-normalised `u_0²` over the accepted points of `n` raw indices of
/// `sampler`, and the fraction of them accepted.
fn region_mean(env: &Env, sys: &dyn System, sampler: &Sampler, n: u64) -> Result<(f64, f64)> {
    let set = sample_with(env.compute, sys, sampler, SampleRequest::Raw(n), 0, &|_| {})?;
    let b = sys.bounds()[0];
    let d = sys.dim();
    let sum: f64 = set
        .states
        .chunks(d)
        .map(|x| {
            let u = 2.0 * (x[0] - b.lo) / b.width() - 1.0;
            u * u
        })
        .sum();
    Ok((sum / set.len() as f64, set.len() as f64 / n as f64))
}

/// Fewest accepted points (expected) an N of a region case must give.
const MIN_ACCEPTED: f64 = 64.0;

/// Seeds of the references (apart from every replicate's).
const REFERENCE_SEED: u64 = 1_000_000;

/// Part 2: means over the energy regions.
fn region_means(config: &StudyConfig, env: &Env, study: &mut Study) -> Result<()> {
    for (name, sys) in region_systems()? {
        let case = format!("region {name} ({}-D)", sys.dim());
        env.progress.begin(&case, None);
        let ref_n = 16 * config.sizes().last().copied().unwrap_or(config.max_n);
        let refs = (0..4)
            .map(|r| {
                region_mean(
                    env,
                    sys.as_ref(),
                    &Sampler::new(SamplerKind::Sobol, REFERENCE_SEED + r),
                    ref_n,
                )
            })
            .collect::<Result<Vec<(f64, f64)>>>()?;
        let acceptance = refs.iter().map(|r| r.1).sum::<f64>() / refs.len() as f64;
        let values: Vec<f64> = refs.iter().map(|r| r.0).collect();
        let reference = super::replicates::MeanSe::of(&values);
        study.references.push(Reference {
            case: case.clone(),
            value: reference.mean,
            se: reference.se,
            how: format!(
                "mean of 4 scrambled-Sobol replicates at {ref_n} raw indices (acceptance {acceptance:.3e})"
            ),
        });
        // N raw indices from where they hold enough accepted points.
        let sizes: Vec<u64> = config
            .sizes()
            .into_iter()
            .filter(|&n| n as f64 * acceptance >= MIN_ACCEPTED)
            .collect();
        for &kind in &config.samplers {
            for &n in &sizes {
                let estimates = seeds(kind, config.replicates)
                    .into_iter()
                    .map(|seed| {
                        region_mean(env, sys.as_ref(), &Sampler::new(kind, seed), n).map(|r| r.0)
                    })
                    .collect::<Result<Vec<f64>>>()?;
                study
                    .points
                    .push(point(&case, kind, n, &estimates, reference.mean));
            }
        }
        env.progress.finish();
    }
    Ok(())
}

/// The EDMD configuration of part 3 at `n` raw indices of `sampler`.
fn fit_config(n: u64, sampler: Sampler) -> EdmdConfig {
    let mut c = EdmdConfig::new(SystemSpec::Builtin(SystemKind::Pendulum));
    c.samples = SampleRequest::Raw(n);
    c.sampler = sampler;
    c.dictionary = DictionarySpec::Rbf(RbfSpec::halton(100));
    c.kde = KdeOptions {
        rcond: Some(1e-12),
        ..KdeOptions::default()
    };
    c.validation = Validation::Seeded { count: 64, seed: 1 };
    c.steps = Some(100);
    c
}

/// Part 3: `A` and the model's MAE against N.
fn koopman_matrices(config: &StudyConfig, env: &Env, study: &mut Study) -> Result<()> {
    let quiet = Env {
        progress: &crate::util::progress::Silent,
        ..env.clone()
    };
    env.progress.begin("A of EDMD-RBF100 on the pendulum", None);
    let ref_n = 16 * config.sizes().last().copied().unwrap_or(config.max_n);
    let reference = edmd::run(
        &fit_config(ref_n, Sampler::new(SamplerKind::Sobol, REFERENCE_SEED)),
        &quiet,
    )?;
    let a_ref = reference.model.a.clone();
    let case_a = "A pendulum RBF100".to_string();
    study.references.push(Reference {
        case: case_a.clone(),
        value: a_ref.norm(),
        se: f64::NAN,
        how: format!("||A|| of one scrambled-Sobol fit at {ref_n} raw indices, rcond 1e-12"),
    });
    for &kind in &config.samplers {
        for &n in &config.sizes() {
            let mut deviations = Vec::new();
            let mut mae: [Vec<f64>; 3] = Default::default();
            for seed in seeds(kind, config.replicates) {
                let run = edmd::run(&fit_config(n, Sampler::new(kind, seed)), &quiet)?;
                deviations.push((&run.model.a - &a_ref).norm() / a_ref.norm());
                let stats = &run
                    .method
                    .mae
                    .iter()
                    .find(|(r, _)| *r == crate::fit::eval::Rollout::Reencode)
                    .ok_or_else(|| Error::Internal("no re-encoded rollout".into()))?
                    .1;
                for (slot, step) in mae.iter_mut().zip([1usize, 10, 100]) {
                    slot.push(stats.mean[step][0]);
                }
            }
            study.points.push(point(&case_a, kind, n, &deviations, 0.0));
            for (values, step) in mae.iter().zip([1usize, 10, 100]) {
                // The model's error itself (not an error of an estimate): its mean.
                let mean = values.iter().sum::<f64>() / values.len() as f64;
                study.points.push(StudyPoint {
                    case: format!("MAE theta step {step} pendulum RBF100"),
                    sampler: kind,
                    n,
                    error: mean,
                    mean,
                });
            }
        }
    }
    env.progress.finish();
    Ok(())
}

/// The rate of every case and sampler over all its N.
fn rates(points: &[StudyPoint]) -> Vec<Rate> {
    let mut keys: Vec<(String, SamplerKind)> = Vec::new();
    for p in points {
        if !keys.iter().any(|(c, s)| *c == p.case && *s == p.sampler) {
            keys.push((p.case.clone(), p.sampler));
        }
    }
    keys.into_iter()
        .map(|(case, sampler)| {
            let (x, y): (Vec<f64>, Vec<f64>) = points
                .iter()
                .filter(|p| p.case == case && p.sampler == sampler)
                .map(|p| (p.n as f64, p.error))
                .unzip();
            let (slope, ci95) = log_log_slope(&x, &y);
            Rate {
                case,
                sampler,
                slope,
                ci95,
                points: x.len(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_slope_of_a_power_law_is_its_exponent() {
        let x: Vec<f64> = (8..20).map(|k| 2f64.powi(k)).collect();
        let y: Vec<f64> = x.iter().map(|n| 3.0 * n.powf(-0.75)).collect();
        let (s, ci) = log_log_slope(&x, &y);
        assert!((s + 0.75).abs() < 1e-12, "{s}");
        assert!(ci < 1e-10, "{ci}");
    }

    #[test]
    fn sizes_are_every_fourth_power_of_two_to_the_largest() {
        let c = StudyConfig {
            max_n: 5000,
            ..Default::default()
        };
        assert_eq!(c.sizes(), [256, 1024, 4096]);
    }
}
