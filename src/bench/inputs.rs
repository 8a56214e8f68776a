//! The data and kernels the cases work on, built once outside the timed runs.

use super::{BenchConfig, FLOW_SUBSTEPS};
use crate::backend::cpu::Cpu;
use crate::backend::gpu::{
    FlowKernel, Gpu, GramKernel, GramLayout, GramPrecision, GramSource, PeakAcc, PointsKernel,
    Precision, Real, SampleKernel,
};
use crate::error::{Error, Result};
use crate::integrate::Integrator;
use crate::kde::Solver;
use crate::observables::dictionary::Dictionary;
use crate::observables::polynomial::{PolynomialDictionary, PolynomialSpec};
use crate::observables::switching::{SwitchDictionary, SwitchForm, SwitchSpec};
use crate::observables::{Observables, RbfDictionary, RbfWidth};
use crate::sampling::qmc::Halton;
use crate::sampling::{sample, SampleRequest, Sampler, SamplerKind};
use crate::system::{Cable3, Cable3Params, FileSystem, Pendulum, PendulumParams, System};

/// The data and kernels the cases work on, built once (pipelines compile here, outside
/// the timed runs): the largest accepted cable3 set (prefixes for smaller N), its stand-in
/// successors, the dictionaries and their rows lifted beforehand, the GPU's kernels.
pub struct Inputs {
    pub(super) cable3: Cable3,
    pub(super) pendulum: Pendulum,
    /// `systems/cable3.toml` and `systems/pendulum.toml`: the built-ins as system files.
    pub(super) cable3_file: FileSystem,
    pub(super) pendulum_file: FileSystem,
    /// Pendulum states (the accepted set, prefixes for smaller N).
    pub(super) pendulum_states: Vec<f64>,
    pub(super) states: Vec<f64>,
    pub(super) fx: Vec<f64>,
    pub(super) integ: Integrator,
    pub(super) pendulum_integ: Integrator,
    pub(super) pendulum_rbf: RbfDictionary,
    pub(super) halton: Halton,
    /// The points kernel in each precision the adapter has (f64 first), with its label.
    pub(super) points: Vec<(&'static str, PointsKernel)>,
    /// The randomised samplers' points kernels (scrambled Halton, Sobol, Monte Carlo), each
    /// precision the adapter has: the row's name, the precision's label and the kernel.
    pub(super) sampler_points: Vec<(String, &'static str, PointsKernel)>,
    pub(super) sampler: Option<SampleKernel>,
    /// The flow kernels of the four flow systems ([`Cases::flow`]) in f32, beside the
    /// backend's (f64 where the adapter has it): the rows `flow_* ... f32 kernel`.
    pub(super) flow_f32: Vec<FlowKernel>,
    /// Per Gram precision (f64 rows and sums, f32 rows with f64 sums, double-f32) and
    /// layout: its label, the peak it is read against, the RBF and the stored-rows kernels,
    /// and one kernel per dictionary of `lifted`.
    pub(super) grams: Vec<GramKernels>,
    pub(super) dictionaries: Vec<RbfDictionary>,
    /// Dictionaries the Gram kernel lifts in the shader, by name: Legendre polynomials of
    /// total degree 3 on cable3's box (`poly`, m = 84) and Legendre 2 with cable3's switch
    /// values at 5 times × degree 1 (`switch`, m = 133) and integrals at 9 times × degree 2
    /// (`switch_integrals`, m = 196).
    pub(super) lifted: Vec<(&'static str, Dictionary)>,
    /// Per dictionary: its rows lifted beforehand.
    pub(super) stored: Vec<(Vec<f64>, Vec<f64>)>,
}

/// The Gram kernels of one precision and layout ([`Inputs::grams`]).
pub(super) struct GramKernels {
    pub(super) label: &'static str,
    pub(super) peak: PeakAcc,
    pub(super) layout: GramLayout,
    pub(super) rbf: GramKernel,
    pub(super) stored: GramKernel,
    /// One per dictionary of [`Inputs::lifted`].
    pub(super) lifted: Vec<GramKernel>,
}

impl GramKernels {
    /// The kernels of every Gram precision the adapter has (f64 rows and sums, f32 rows
    /// with f64 sums, double-f32) in both layouts (the register-tiled kernel, and the
    /// one-output kernel it replaced, for the ratio).
    fn all(g: &Gpu, shader_f64: bool, lifted: &[(&'static str, Dictionary)]) -> Result<Vec<Self>> {
        let mut precisions = vec![Precision::Df64];
        if shader_f64 {
            precisions.splice(0..0, [Precision::F64, Precision::F32]);
        }
        let mut out = Vec::new();
        for p in precisions {
            for layout in [GramLayout::Register, GramLayout::OneOutput] {
                let label = match (p, layout) {
                    (Precision::F64, GramLayout::Register) => "f64",
                    (Precision::F32, GramLayout::Register) => "f32 rows",
                    (Precision::Df64, GramLayout::Register) => "df64",
                    (Precision::F64, GramLayout::OneOutput) => "f64, one output",
                    (Precision::F32, GramLayout::OneOutput) => "f32 rows, one output",
                    (Precision::Df64, GramLayout::OneOutput) => "df64, one output",
                };
                let peak = match p.gram(shader_f64) {
                    GramPrecision::F64 => PeakAcc::F64,
                    GramPrecision::EmulatedF64 => PeakAcc::Df64,
                };
                let lifted = lifted
                    .iter()
                    .map(|(_, dict)| {
                        let kind = dict
                            .shader_lift()
                            .ok_or_else(|| Error::Gpu("a bench lift is a shader lift".into()))?
                            .kind();
                        GramKernel::with_layout(
                            g.context(),
                            p,
                            GramSource::Lift { dim: 6, kind },
                            layout,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                out.push(Self {
                    label,
                    peak,
                    layout,
                    rbf: GramKernel::with_layout(
                        g.context(),
                        p,
                        GramSource::gaussian_rbf(6),
                        layout,
                    )?,
                    stored: GramKernel::with_layout(g.context(), p, GramSource::Stored, layout)?,
                    lifted,
                });
            }
        }
        Ok(out)
    }
}

/// The dictionaries the Gram kernel lifts in the shader ([`Inputs::lifted`]): Legendre 3 on
/// cable3's box, and Legendre 2 with cable3's switch values (5 times × degree 1) and
/// integrals (9 times × degree 2).
fn lifted_dictionaries(cable3: &Cable3) -> Result<Vec<(&'static str, Dictionary)>> {
    // Legendre 2 with cable3's switch observables.
    let switch_union = |form, times, degree| {
        Dictionary::union(vec![
            Dictionary::Polynomial(PolynomialDictionary::new(
                cable3.bounds(),
                PolynomialSpec::legendre(2),
            )?),
            Dictionary::Switch(SwitchDictionary::new(
                cable3,
                SwitchSpec {
                    times,
                    degree,
                    form,
                },
            )?),
        ])
    };
    Ok(vec![
        (
            "poly",
            Dictionary::Polynomial(PolynomialDictionary::new(
                cable3.bounds(),
                PolynomialSpec::legendre(3),
            )?),
        ),
        ("switch", switch_union(SwitchForm::Values, 5, 1)?),
        (
            "switch_integrals",
            switch_union(SwitchForm::Integrals, 9, 2)?,
        ),
    ])
}

impl Inputs {
    /// The inputs of `config`'s cases, with `gpu`'s kernels when there is one.
    pub fn new(config: &BenchConfig, gpu: Option<&Gpu>) -> Result<Self> {
        config.check()?;
        let cable3 = Cable3::new(Cable3Params::default())?;
        let pendulum = Pendulum::new(PendulumParams::default())?;
        let max_n = config.sizes.iter().copied().max().unwrap_or(0);
        // Inputs: the largest accepted cable3 set, prefixes for smaller N.
        let set = sample(&Cpu, &cable3, SampleRequest::Accepted(max_n), 0, &|_| {})?;
        let fx: Vec<f64> = set.states.iter().map(|v| 0.99 * v).collect();
        let integ = Integrator::new(FLOW_SUBSTEPS)?;
        let cable3_file = crate::system::file::shipped("cable3.toml")?;
        let pendulum_file = crate::system::file::shipped("pendulum.toml")?;
        let pendulum_states =
            sample(&Cpu, &pendulum, SampleRequest::Accepted(max_n), 0, &|_| {})?.states;
        let pendulum_integ = Integrator::for_system(&pendulum);
        let pendulum_rbf = RbfDictionary::halton(&pendulum, 100, RbfWidth::default())?;
        let halton = Halton::new(6)?;
        let lifted = lifted_dictionaries(&cable3)?;
        // Kernels built once (their pipelines compile outside the timed runs).
        let shader_f64 = gpu.is_some_and(|g| g.context().summary().shader_f64);
        let reals: &[(Real, &str)] = if shader_f64 {
            &[(Real::F64, "f64"), (Real::F32, "f32")]
        } else {
            &[(Real::F32, "f32")]
        };
        let points = match gpu {
            Some(g) => reals
                .iter()
                .map(|&(real, label)| Ok((label, PointsKernel::with_real(g.context(), 6, real)?)))
                .collect::<Result<Vec<_>>>()?,
            None => Vec::new(),
        };
        let mut sampler_points = Vec::new();
        if let Some(g) = gpu {
            for &(real, label) in reals {
                for kind in RANDOMISED {
                    let s = Sampler::new(kind, 1);
                    let k = PointsKernel::with_sampler(g.context(), 6, real, &s)?;
                    sampler_points.push((sampler_row(kind), label, k));
                }
            }
        }
        let sampler = gpu
            .map(|g| SampleKernel::new(g.context(), &pendulum))
            .transpose()?;
        let flow_f32 = match gpu.filter(|g| g.context().real() == Real::F64) {
            Some(g) => {
                let systems: [&dyn System; 4] = [&cable3, &cable3_file, &pendulum, &pendulum_file];
                systems
                    .iter()
                    .map(|sys| FlowKernel::with_real(g.context(), *sys, integ.method(), Real::F32))
                    .collect::<Result<Vec<_>>>()?
            }
            None => Vec::new(),
        };
        let grams = match gpu.filter(|_| config.measures(Solver::Gram)) {
            Some(g) => GramKernels::all(g, shader_f64, &lifted)?,
            None => Vec::new(),
        };
        let dictionaries = config
            .rbf_counts
            .iter()
            .map(|&c| RbfDictionary::halton(&cable3, c, RbfWidth::default()))
            .collect::<Result<Vec<_>>>()?;
        // Rows lifted beforehand for the stored-rows reductions.
        let stored: Vec<(Vec<f64>, Vec<f64>)> = dictionaries
            .iter()
            .map(|rbf| {
                let n = config
                    .sizes
                    .iter()
                    .copied()
                    .filter(|&n| {
                        config.runs_gram(rbf.dim(), n)
                            && n * 16 * rbf.dim() as u64 <= config.max_stored_bytes
                    })
                    .max()
                    .unwrap_or(0) as usize;
                let m = rbf.dim();
                let (mut z, mut zf) = (vec![0.0; n * m], vec![0.0; n * m]);
                rbf.lift_batch(&set.states[..n * 6], &mut z)?;
                rbf.lift_batch(&fx[..n * 6], &mut zf)?;
                Ok((z, zf))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cable3,
            pendulum,
            cable3_file,
            pendulum_file,
            pendulum_states,
            states: set.states,
            fx,
            integ,
            pendulum_integ,
            pendulum_rbf,
            halton,
            points,
            sampler_points,
            sampler,
            flow_f32,
            grams,
            dictionaries,
            stored,
            lifted,
        })
    }
}

/// The randomised samplers the bench times beside the Halton sequence.
pub(super) const RANDOMISED: [SamplerKind; 3] = [
    SamplerKind::ScrambledHalton,
    SamplerKind::Sobol,
    SamplerKind::Random,
];

/// The points row of a sampler: `scrambled_halton_6d`.
pub(super) fn sampler_row(kind: SamplerKind) -> String {
    format!("{}_6d", kind.key().replace('-', "_"))
}
