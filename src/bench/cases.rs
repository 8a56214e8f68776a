//! The one list of cases ([`cases`]) that `bkde bench` and criterion both measure, family by
//! family.

use crate::backend::cpu::{self, Cpu, QrReduction};
use crate::backend::gpu::{Gpu, GramLayout, PeakAcc, PeakKernel, PointsMethod};
use crate::backend::{Compute, Reduction};
use crate::error::{Error, Result};
use crate::kde::{default_block, Decomposition, KdeOptions, QrReducer, Solver};
use crate::observables::{Observables, RbfDictionary};
use crate::sampling::stream;
use crate::sampling::{SampleRequest, Sampler};
use crate::system::System;

use super::inputs::{sampler_row, GramKernels, RANDOMISED};
use super::{
    fixtures, BenchConfig, Case, Inputs, Unit, FLOW_SUBSTEPS, ONE_OUTPUT_MAX_N, SAMPLE_KERNEL_BLOCK,
};

/// The GPU's Gram rows of one RBF dictionary at `n` rows: every precision and layout of
/// `grams` from the states `(x, f)` (lifted in the shader), and from the rows lifted
/// beforehand when they are given.
fn gpu_gram_cases<'a>(
    g: &'a Gpu,
    grams: &'a [GramKernels],
    rbf: &'a RbfDictionary,
    (x, f): (&'a [f64], &'a [f64]),
    stored_rows: Option<(&'a [f64], &'a [f64])>,
    n: u64,
    out: &mut Vec<Case<'a>>,
) {
    let m = rbf.dim();
    let mf = m as f64;
    let gram_gflop = 4.0 * n as f64 * mf * mf / 1e9;
    for k in grams {
        // The one-output kernel is there for the ratio: up to 1e6 rows.
        if k.layout == GramLayout::OneOutput && n > ONE_OUTPUT_MAX_N {
            continue;
        }
        let device = format!("{} {}", gpu_name(g), k.label);
        let k_rbf = &k.rbf;
        out.push(
            Case::new(
                format!("gram_rbf_m{m}"),
                device.clone(),
                n,
                gram_gflop,
                Unit::Gflops,
                move || k_rbf.sums_rbf(g.context(), rbf, x, f).map(|_| ()),
            )
            .against(k.peak),
        );
        if let Some((zs, zfs)) = stored_rows {
            let k_stored = &k.stored;
            out.push(
                Case::new(
                    format!("gram_stored_m{m}"),
                    device,
                    n,
                    gram_gflop,
                    Unit::Gflops,
                    move || k_stored.sums_stored(g.context(), m, zs, zfs).map(|_| ()),
                )
                .against(k.peak),
            );
        }
    }
}

/// Every case of `config` on the CPU (when `cpu`) and on `gpu` (when given), on `inputs`:
/// the one list `bkde bench` and criterion measure.
///
/// Kernels: Halton points (6-D), sampling (pendulum), the flow map (cable3, 10 substeps),
/// and per RBF width (cable3, 100 and 500 RBFs: m = 106, 506) the reductions of the two
/// solvers — `gram_rbf` (lift + Gram sums, CPU and GPU), `qr_rbf` (lift + streamed QR of
/// `[Z | Z']`), the same on rows lifted beforehand (`gram_stored`, `qr_stored`), and the
/// solve from the factor (`solve_qr`, `solve_gram`); the Gram sums of Legendre polynomials
/// and of Legendre 2 with cable3's switch observables (the values 5 × 1 and the integrals
/// 9 × 2), lifted on the CPU and in the shader (`gram_poly_m84`, `gram_switch_m133`,
/// `gram_switch_integrals_m196`). FLOPs: the Gram `4 N m²` (R and Q),
/// the QR `8 N m²` (a QR of `N x 2m`, `2 N (2m)²`). With `config.train`, one training
/// epoch of the Table I and Table II shapes on the native CPU trainer (`train_epoch_*`),
/// and with a hardware GPU on burn's wgpu backend (also at 4x the mini-batch).
pub fn cases<'a>(
    config: &'a BenchConfig,
    inputs: &'a Inputs,
    cpu: bool,
    gpu: Option<&'a Gpu>,
) -> Result<Vec<Case<'a>>> {
    let mut backends: Vec<(String, &'a dyn Compute)> = Vec::new();
    if cpu {
        backends.push(("cpu".into(), &Cpu));
    }
    if let Some(g) = gpu {
        backends.push((gpu_name(g), g));
    }
    let c = Cases {
        config,
        inputs,
        cpu,
        gpu,
        backends,
    };
    let mut out: Vec<Case> = Vec::new();
    if let Some(g) = gpu {
        c.peaks(g, &mut out)?;
    }
    for (i, &n) in config.sizes.iter().enumerate() {
        c.points(n, &mut out);
        c.sampling(n, &mut out);
        c.flow(n, &mut out);
        c.stream(n, &mut out);
        c.reductions(n, i == 0, &mut out)?;
        c.lifted_grams(n, &mut out);
    }
    if cpu && config.train {
        c.training(&mut out)?;
        c.mpc(&mut out)?;
    }
    c.gpu_training(&mut out)?;
    out.retain(|j| config.selects(&j.kernel));
    if out.is_empty() {
        return Err(Error::invalid(
            "bench --only",
            format!("{:?}", config.only),
            "a part of a kernel name (halton, sample, flow, gram, qr, fma_peak, train, ...)",
        ));
    }
    Ok(out)
}

/// A GPU's name in the bench table.
fn gpu_name(g: &Gpu) -> String {
    format!("gpu ({})", g.context().summary().name)
}

/// What every family of cases needs: the configuration, the inputs, the devices.
struct Cases<'a> {
    config: &'a BenchConfig,
    inputs: &'a Inputs,
    cpu: bool,
    gpu: Option<&'a Gpu>,
    /// The CPU and the GPU as [`Compute`] devices, with their names.
    backends: Vec<(String, &'a dyn Compute)>,
}

impl<'a> Cases<'a> {
    /// The adapter's multiply-add peak through each accumulator, once: the Gram rows'
    /// GFLOP/s are read against it (f64 or emulated f64, as the row's device says).
    fn peaks(&self, g: &'a Gpu, out: &mut Vec<Case<'a>>) -> Result<()> {
        let ctx = g.context();
        let invocations: u64 = if ctx.summary().software {
            1 << 16
        } else {
            1 << 20
        };
        let mut accs = vec![PeakAcc::F32, PeakAcc::Df64];
        if ctx.summary().shader_f64 {
            accs.insert(1, PeakAcc::F64);
        }
        for acc in accs {
            let k = PeakKernel::new(ctx, acc)?;
            out.push(
                Case::new(
                    format!("fma_peak_{}", acc.key()),
                    gpu_name(g),
                    invocations,
                    PeakKernel::flops(invocations) / 1e9,
                    Unit::Gflops,
                    move || k.run(ctx, invocations),
                )
                .peak_of(acc),
            );
        }
        Ok(())
    }

    /// Sampler points, 6-D: the CPU's, the GPU's Halton walks and every point from scratch,
    /// and the GPU's randomised samplers.
    fn points(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            cable3,
            halton,
            points,
            sampler_points,
            ..
        } = self.inputs;
        let (cpu, gpu, nu) = (self.cpu, self.gpu, n as usize);
        if cpu {
            let mut buf = vec![0.0; nu * 6];
            out.push(Case::new(
                "halton_6d",
                "cpu",
                n,
                n as f64,
                Unit::Points,
                move || halton.fill(0, &mut buf),
            ));
            // The randomised samplers beside it (their tables built outside the timing).
            for kind in RANDOMISED {
                let Ok(s) = Sampler::new(kind, 1).prepare(6) else {
                    continue;
                };
                let mut buf = vec![0.0; nu * 6];
                out.push(Case::new(
                    sampler_row(kind),
                    "cpu",
                    n,
                    n as f64,
                    Unit::Points,
                    move || s.fill(0, &mut buf),
                ));
            }
        }
        let Some(g) = gpu else {
            return;
        };
        let bounds = cable3.bounds();
        // Per precision, the walks (what the sampler uses) and every point from scratch for
        // the ratio (in f64 the walk is the direct radical inverse of each index).
        for (real, k) in points {
            for (method, label) in [(PointsMethod::Walk, ""), (PointsMethod::Direct, " direct")] {
                out.push(Case::new(
                    "halton_6d",
                    format!("{} {real}{label}", gpu_name(g)),
                    n,
                    n as f64,
                    Unit::Points,
                    move || {
                        k.run_with(g.context(), bounds, 0, n, false, method)
                            .map(|_| ())
                    },
                ));
            }
        }
        for (row, real, k) in sampler_points {
            out.push(Case::new(
                row.clone(),
                format!("{} {real}", gpu_name(g)),
                n,
                n as f64,
                Unit::Points,
                move || k.run(g.context(), bounds, 0, n, false).map(|_| ()),
            ));
        }
    }

    /// Sampling (Halton + energy filter + compaction, pendulum raw indices) on every
    /// device, and the GPU's sampling kernel alone.
    fn sampling(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            pendulum, sampler, ..
        } = self.inputs;
        let gpu = self.gpu;
        for (name, c) in &self.backends {
            let c = *c;
            out.push(Case::new(
                "sample_pendulum",
                name,
                n,
                n as f64,
                Unit::Points,
                move || c.sample_block(pendulum, 0, n).map(|_| ()),
            ));
        }
        // The sampling kernel alone: Halton walks, energy filter and compaction, the kept
        // offsets and flags read back, without `sample_block`'s host part (the undecided
        // points decided and every accepted state computed in f64 on the host).
        if let (Some(g), Some(k)) = (gpu, sampler) {
            out.push(Case::new(
                "sample_kernel_pendulum",
                gpu_name(g),
                n,
                n as f64,
                Unit::Points,
                move || {
                    let mut at = 0;
                    while at < n {
                        let c = (n - at).min(SAMPLE_KERNEL_BLOCK);
                        k.candidates(g.context(), pendulum, at, c, false)?;
                        at += c;
                    }
                    Ok(())
                },
            ));
        }
    }

    /// The flow map, 10 substeps, switch location on, work in RK4 substeps: cable3 and the
    /// pendulum, each as the built-in and as its system file (`*_file_*`: the compiled
    /// bytecode on the CPU, the generated kernel on the GPU), side by side.
    fn flow(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            cable3,
            pendulum,
            cable3_file,
            pendulum_file,
            states,
            pendulum_states,
            integ,
            flow_f32,
            ..
        } = self.inputs;
        let nu = n as usize;
        let systems: [(&'static str, &'a dyn System, &'a [f64]); 4] = [
            ("flow_cable3_10_substeps", cable3, &states[..nu * 6]),
            (
                "flow_cable3_file_10_substeps",
                cable3_file,
                &states[..nu * 6],
            ),
            (
                "flow_pendulum_10_substeps",
                pendulum,
                &pendulum_states[..nu * 2],
            ),
            (
                "flow_pendulum_file_10_substeps",
                pendulum_file,
                &pendulum_states[..nu * 2],
            ),
        ];
        let work = (nu * FLOW_SUBSTEPS) as f64;
        for (i, (kernel, sys, x)) in systems.into_iter().enumerate() {
            for (name, c) in &self.backends {
                let c = *c;
                out.push(Case::new(
                    kernel,
                    name,
                    n,
                    work,
                    Unit::Substeps,
                    move || c.flow_map(sys, integ, x).map(|_| ()),
                ));
            }
            // The same flow in f32 kernels beside the backend's f64 ones.
            if let (Some(g), Some(k)) = (self.gpu, flow_f32.get(i)) {
                out.push(Case::new(
                    kernel,
                    format!("{} f32 kernel", gpu_name(g)),
                    n,
                    work,
                    Unit::Substeps,
                    move || k.run(g.context(), sys, integ, x, None, 1).map(|_| ()),
                ));
            }
        }
    }

    /// The whole streamed QMC Gram of `bkde edmd` / a KDE fit: Halton blocks of
    /// `sampling::BLOCK` indices sampled, stepped and reduced one after the other
    /// (pendulum, 100 RBFs: m = 102), work in raw Halton indices. Each block costs the
    /// sampler's, the flow map's and the reduction's transfers and waits, which this row
    /// shows against the kernels' own rows. The CPU up to 1e6.
    fn stream(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            pendulum,
            pendulum_integ,
            pendulum_rbf,
            ..
        } = self.inputs;
        let config = self.config;
        if config.measures(Solver::Gram) {
            for (name, c) in &self.backends {
                if name == "cpu" && n > ONE_OUTPUT_MAX_N {
                    continue;
                }
                let (c, integ, rbf) = (*c, pendulum_integ, pendulum_rbf);
                out.push(Case::new(
                    format!("qmc_gram_pendulum_m{}", rbf.dim()),
                    name,
                    n,
                    n as f64,
                    Unit::Indices,
                    move || {
                        stream::qmc_gram(c, pendulum, integ, rbf, SampleRequest::Raw(n), 0, &|_| {})
                            .map(|_| ())
                    },
                ));
            }
        }
    }

    /// The Gram sums of each dictionary of `lifted` (Legendre 3, m = 84; Legendre 2 with
    /// cable3's switch values, m = 133, and integrals, m = 196), lifted on the CPU and in
    /// the shader
    /// (`z_poly.wgsl`, `z_switch.wgsl`).
    fn lifted_grams(&self, n: u64, out: &mut Vec<Case<'a>>) {
        let Inputs {
            states,
            fx,
            grams,
            lifted,
            ..
        } = self.inputs;
        let (config, nu) = (self.config, n as usize);
        if !config.measures(Solver::Gram) {
            return;
        }
        for (i, (label, dict)) in lifted.iter().enumerate() {
            let m = dict.dim() as f64;
            let gflop = 4.0 * n as f64 * m * m / 1e9;
            let name = format!("gram_{label}_m{}", dict.dim());
            let (x, f) = (&states[..nu * 6], &fx[..nu * 6]);
            if self.cpu {
                out.push(Case::new(
                    name.clone(),
                    "cpu",
                    n,
                    gflop,
                    Unit::Gflops,
                    move || cpu::gram(dict, x, f).map(|_| ()),
                ));
            }
            let (Some(g), Some(lift)) = (self.gpu, dict.shader_lift()) else {
                continue;
            };
            for k in grams {
                if k.layout == GramLayout::OneOutput && n > ONE_OUTPUT_MAX_N {
                    continue;
                }
                let device = format!("{} {}", gpu_name(g), k.label);
                let (lift, kernel) = (lift.clone(), &k.lifted[i]);
                out.push(
                    Case::new(name.clone(), device, n, gflop, Unit::Gflops, move || {
                        kernel.sums_lift(g.context(), &lift, x, f).map(|_| ())
                    })
                    .against(k.peak),
                );
            }
        }
    }

    /// The two solvers' reductions per RBF width: the Gram sums (CPU, every GPU precision
    /// and layout), the streamed QR, each from the states (lifted inside) and from rows
    /// lifted beforehand; and, at the first size, the solve from the factor.
    fn reductions(&self, n: u64, first: bool, out: &mut Vec<Case<'a>>) -> Result<()> {
        let Inputs {
            states,
            fx,
            grams,
            dictionaries,
            stored,
            ..
        } = self.inputs;
        let (config, cpu, gpu, nu) = (self.config, self.cpu, self.gpu, n as usize);
        let x = &states[..nu * 6];
        let f = &fx[..nu * 6];
        for (rbf, rows) in dictionaries.iter().zip(stored) {
            let m = rbf.dim();
            if !config.runs_gram(m, n) {
                continue;
            }
            let mf = m as f64;
            let gram_gflop = 4.0 * n as f64 * mf * mf / 1e9;
            let qr_gflop = 8.0 * n as f64 * mf * mf / 1e9;
            let fits_stored = nu * m <= rows.0.len();
            let (z, zf) = (
                &rows.0[..nu.min(rows.0.len() / m) * m],
                &rows.1[..nu.min(rows.1.len() / m) * m],
            );
            if config.measures(Solver::Gram) {
                if cpu {
                    out.push(Case::new(
                        format!("gram_rbf_m{m}"),
                        "cpu",
                        n,
                        gram_gflop,
                        Unit::Gflops,
                        move || cpu::gram(rbf, x, f).map(|_| ()),
                    ));
                    if fits_stored {
                        out.push(Case::new(
                            format!("gram_stored_m{m}"),
                            "cpu",
                            n,
                            gram_gflop,
                            Unit::Gflops,
                            move || cpu::gram_lifted(m, z, zf).map(|_| ()),
                        ));
                    }
                }
                if let Some(g) = gpu {
                    let stored_rows = fits_stored.then(|| (&rows.0[..nu * m], &rows.1[..nu * m]));
                    gpu_gram_cases(g, grams, rbf, (x, f), stored_rows, n, out);
                }
            }
            if config.measures(Solver::Qr) && cpu {
                out.push(Case::new(
                    format!("qr_rbf_m{m}"),
                    "cpu",
                    n,
                    qr_gflop,
                    Unit::Gflops,
                    move || {
                        let mut r = Box::new(QrReduction::new(rbf, default_block(m))?);
                        r.push(x, f)?;
                        r.finish().map(|_| ())
                    },
                ));
                if fits_stored {
                    out.push(Case::new(
                        format!("qr_stored_m{m}"),
                        "cpu",
                        n,
                        qr_gflop,
                        Unit::Gflops,
                        move || {
                            let mut r = QrReducer::new(m, 6, default_block(m))?;
                            r.push(z, zf)?;
                            r.finish().map(|_| ())
                        },
                    ));
                }
            }
            // A merge of two shards' factors (the QR of `2w x w`) costs the same whatever N:
            // once, at the first size.
            if first && cpu && config.measures(Solver::Qr) {
                let mut r = QrReducer::new(m, 6, default_block(m))?;
                let (mut z, mut zf) = (vec![0.0; nu * m], vec![0.0; nu * m]);
                rbf.lift_batch(x, &mut z)?;
                rbf.lift_batch(f, &mut zf)?;
                r.push(&z, &zf)?;
                let part = r.finish_partial()?;
                out.push(Case::new(
                    format!("merge_m{m}"),
                    "cpu",
                    n,
                    1.0,
                    Unit::Merges,
                    move || part.merge(&part).map(|_| ()),
                ));
            }
            // The solve from a factor costs the same whatever N: once, at the first size.
            if first && cpu {
                let factor = crate::backend::reduce(&Cpu, rbf, Solver::Qr, x, f)?;
                for &solver in &config.solvers {
                    let factor = factor.clone();
                    out.push(Case::new(
                        format!("solve_{solver}_m{m}"),
                        "cpu",
                        n,
                        1.0,
                        Unit::Solves,
                        move || {
                            let opts = KdeOptions::new(solver);
                            Decomposition::new(&factor, solver)?
                                .solve(opts.cutoff(factor.n_samples(), factor.dim()))
                                .map(|_| ())
                        },
                    ));
                }
            }
        }
        Ok(())
    }

    /// One training epoch of the paper's shapes on the native CPU trainer, and one
    /// evaluation of the variable-projection objective with its gradient.
    fn training(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        for fixtures::Shape {
            name,
            d,
            hidden,
            n,
            batch,
        } in fixtures::table_shapes()
        {
            let mut epoch = fixtures::BenchEpoch::new(d, hidden, n, batch)?;
            out.push(Case::new(
                format!("train_epoch_{name}"),
                "cpu (native trainer)",
                n as u64,
                n as f64,
                Unit::Samples,
                move || epoch.run(),
            ));
            let eval = fixtures::BenchEval::new(d, hidden, n)?;
            out.push(Case::new(
                format!("varpro_eval_{name}"),
                "cpu (f64 host encoder, exact QR)",
                n as u64,
                n as f64,
                Unit::Samples,
                move || eval.run(),
            ));
        }
        Ok(())
    }

    /// The MPC step of `bkde control` at the pendulum's shape (m = 102, p = 1) and the
    /// cable3 Table II shape (m = 506, p = 3), horizon 20: a linear model's one QP, and a
    /// bilinear model's SQP.
    fn mpc(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        for (name, m, d, p) in [("pendulum", 102, 2, 1), ("cable3", 506, 6, 3)] {
            let step = fixtures::BenchMpc::new(m, d, p, 20)?;
            out.push(Case::new(
                format!("mpc_step_{name}_h20"),
                "cpu (condensed QP, clarabel)",
                m as u64,
                1.0,
                Unit::Steps,
                move || step.run(),
            ));
            use crate::control::{mpc::Prediction, ModelClass};
            for (prefix, prediction) in [
                ("nmpc", Prediction::Reencoded),
                ("nmpc_lifted", Prediction::Lifted),
            ] {
                let step =
                    fixtures::BenchMpc::of_class(m, d, p, 20, ModelClass::Bilinear, prediction)?;
                out.push(Case::new(
                    format!("{prefix}_step_{name}_h20"),
                    format!(
                        "cpu (bilinear model, {prediction} prediction, SQP: at most 3 clarabel \
                         QPs, cold start)"
                    ),
                    m as u64,
                    1.0,
                    Unit::Steps,
                    move || step.run(),
                ));
            }
        }
        Ok(())
    }

    /// burn's training epoch on the GPU (the trainer's own loop): at the paper's mini-batch
    /// and at 4x it, so that per-batch costs (launches, synchronisation) show apart from the
    /// arithmetic. Skipped on a software adapter unless asked for by name (`--only
    /// train_epoch`): on lavapipe an epoch takes 8-22 s.
    fn gpu_training(&self, out: &mut Vec<Case<'a>>) -> Result<()> {
        let (config, gpu) = (self.config, self.gpu);
        if let Some(g) = gpu.filter(|g| {
            config.train
                && config.selects("train_epoch")
                && (!g.context().summary().software
                    || config.only.iter().any(|o| o.starts_with("train_epoch")))
        }) {
            let burn = crate::encoder::burn_device(Some(g.context()))?;
            for fixtures::Shape {
                name,
                d,
                hidden,
                n,
                batch,
            } in fixtures::table_shapes()
            {
                for (suffix, b) in [("", batch), ("_batch4x", 4 * batch)] {
                    let mut epoch = fixtures::BenchBurnEpoch::new(d, hidden, n, b, &burn.device)?;
                    out.push(Case::new(
                        format!("train_epoch_{name}{suffix}"),
                        format!("{} (burn wgpu, batch {b})", gpu_name(g)),
                        n as u64,
                        n as f64,
                        Unit::Samples,
                        move || epoch.run().map(|_| ()),
                    ));
                }
            }
        }
        Ok(())
    }
}
