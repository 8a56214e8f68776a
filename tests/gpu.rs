//! GPU kernels against the CPU f64 reference, on whatever adapter is present (lavapipe in
//! CI); each test skips with a message where there is none.

mod common;

use std::sync::Arc;

use bkde::backend::cpu::{
    gram as gram_cpu, sample_block as sample_block_cpu, sample_block_with as sample_block_with_cpu,
};
use bkde::backend::gpu::{
    GpuContext, GpuOptions, GpuPrecision, GramKernel, GramLayout, GramSource, PointsKernel,
    PointsMethod, Precision, Real, SampleKernel,
};
use bkde::backend::reduce;
use bkde::experiment::Env;
use bkde::kde::{solve, KdeOptions, Solver};
use bkde::sampling::qmc::Halton;
use bkde::sampling::sampler::{Sampler, SamplerKind};
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, Pendulum, PendulumParams, System};
use bkde::util::choice::Choice;
use bkde::{Compute, Cpu, Integrator, Observables, RbfDictionary, RbfWidth};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use common::{gpu, gpu_at, gpu_reals, gpu_with, gpus, max_abs_diff};

macro_rules! need_gpu {
    () => {
        match gpu() {
            Some(ctx) => ctx,
            None => return,
        }
    };
}

#[test]
fn gram_of_lifted_rows_matches_the_cpu() {
    for ctx in gpus() {
        gram_of_lifted_rows_case(ctx);
    }
}

fn gram_of_lifted_rows_case(ctx: &Arc<GpuContext>) {
    let sys = pendulum();
    let rbf = RbfDictionary::halton(&sys, 40, RbfWidth::default()).unwrap();
    let x = region_states(&sys, 3_000, 11);
    let fx = Cpu
        .flow_map(&sys, &Integrator::new(20).unwrap(), &x)
        .unwrap();
    let m = rbf.dim();
    let (mut z, mut zf) = (vec![0.0; x.len() / 2 * m], vec![0.0; x.len() / 2 * m]);
    rbf.lift_batch(&x, &mut z).unwrap();
    rbf.lift_batch(&fx, &mut zf).unwrap();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone())
        .gram_lifted(m, &z, &zf)
        .unwrap();
    let cpu = Cpu.gram_lifted(m, &z, &zf).unwrap();
    // f64 rows: the CPU's products, summed in another order (3,000 terms, ~1e-15); f32
    // rows (relative 6e-8 each), summed in f64 or double-f32: 1e-6.
    let tol = match ctx.real() {
        Real::F64 => 1e-13,
        Real::F32 => 1e-6,
    };
    let rel = |a: &nalgebra::DMatrix<f64>, b: &nalgebra::DMatrix<f64>| (a - b).norm() / b.norm();
    let (er, eq) = (rel(&gpu.r, &cpu.r), rel(&gpu.q, &cpu.q));
    eprintln!("stored rows, {}: R {er:e}, Q {eq:e}", ctx.precision());
    assert!(er < tol, "{}: R {er:e}", ctx.precision());
    assert!(eq < tol, "{}: Q {eq:e}", ctx.precision());
    assert_eq!(gpu.n, cpu.n);
}

fn pendulum() -> Pendulum {
    Pendulum::new(PendulumParams::default()).unwrap()
}
fn cable3() -> Cable3 {
    Cable3::new(Cable3Params::default()).unwrap()
}

/// Random states of the sampling region, seeded (the validation-state generator).
fn region_states(sys: &dyn System, n: usize, seed: u64) -> Vec<f64> {
    bkde::data::random_region_states(sys, n, seed).unwrap()
}

/// Tolerance of a GPU Halton point against the CPU's exact one. f32: the Horner radical
/// inverse (~1 ulp) then `lo + width * u` (~1 ulp of the coordinate): 4 f32 ulps of the
/// largest coordinate of the box. f64: the radical inverse is the CPU's bit for bit (the
/// same exact integers, one correctly rounded division), and `lo + width * u` may be fused
/// into one fma by a driver: 1 f64 ulp of the largest coordinate (lavapipe: bit for bit).
fn point_tol(real: Real, bounds: &[bkde::system::Interval]) -> f64 {
    let largest = bounds
        .iter()
        .map(|b| b.lo.abs().max(b.hi.abs()))
        .fold(0.0, f64::max);
    match real {
        Real::F32 => 4.0 * f32::EPSILON as f64 * largest,
        Real::F64 => f64::EPSILON * largest,
    }
}

#[test]
fn halton_points_match_the_cpu_at_each_precision() {
    for ctx in gpus() {
        halton_points_case(ctx);
    }
}

fn halton_points_case(ctx: &Arc<GpuContext>) {
    let sys = cable3();
    let kernel = PointsKernel::new(ctx, 6).unwrap();
    let start = 123_456;
    let n = 100_000;
    let gpu = kernel.run(ctx, sys.bounds(), start, n, true).unwrap();
    let mut cpu = Halton::new(6).unwrap().points(start, n as usize).unwrap();
    for p in cpu.chunks_mut(6) {
        for (v, b) in p.iter_mut().zip(sys.bounds()) {
            *v = b.lo + b.width() * *v;
        }
    }
    let tol = point_tol(ctx.real(), sys.bounds());
    let err = max_abs_diff(&gpu, &cpu);
    let exact = gpu.iter().zip(&cpu).filter(|(a, b)| a == b).count();
    eprintln!(
        "halton {}: max abs error {err:e} (tol {tol:e}), {exact} of {} values bit for bit",
        ctx.precision(),
        cpu.len()
    );
    assert!(err <= tol, "{err} > {tol}");
}

/// The digit counter's claim (`halton.wgsl`): a walked point is the point computed from
/// scratch bit for bit (the same f32 divisions on the same operands), over carries past the
/// counters' fourth digit in every base, from unaligned starts below and past 2^32.
#[test]
fn halton_walks_equal_the_points_from_scratch_bit_for_bit() {
    for ctx in gpus() {
        halton_walks_case(ctx);
    }
}

fn halton_walks_case(ctx: &Arc<GpuContext>) {
    for dim in [2, 6] {
        let kernel = PointsKernel::new(ctx, dim).unwrap();
        let bounds = vec![bkde::system::Interval::new(-1.5, 2.5); dim];
        // From an unaligned start, and across 2^32 and past 2^40 (the 64-bit counters).
        for start in [7, 3_000_001, (1 << 32) - 20_001, (1 << 40) + 12_345] {
            let walked = kernel
                .run_with(ctx, &bounds, start, 60_000, true, PointsMethod::Walk)
                .unwrap();
            let direct = kernel
                .run_with(ctx, &bounds, start, 60_000, true, PointsMethod::Direct)
                .unwrap();
            assert_eq!(walked.len(), direct.len());
            let differ = walked
                .iter()
                .zip(&direct)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!(differ, 0, "{dim}-D from {start}: {differ} values differ");
        }
    }
}

/// The Halton walks (`halton.wgsl`: 16 indices per invocation from a multiple of 16, a digit
/// counter per coordinate) on blocks that start and end inside a walk, one of a single
/// index, the indices on either side of 2^32 (the index's high word, `u64.wgsl`) and the
/// last the CPU takes: the points against the CPU's exact values, and the sampled sets
/// against the CPU's.
#[test]
fn halton_walks_cover_unaligned_blocks_across_2_pow_32_up_to_2_pow_53() {
    for ctx in gpus() {
        unaligned_blocks_case(ctx);
    }
}

fn unaligned_blocks_case(ctx: &Arc<GpuContext>) {
    let sys = pendulum();
    let points = PointsKernel::new(ctx, 2).unwrap();
    let sampler = SampleKernel::new(ctx, &sys).unwrap();
    let halton = Halton::new(2).unwrap();
    let end = bkde::backend::gpu::MAX_GPU_INDEX;
    let u32_end = 1u64 << 32;
    let tol = point_tol(ctx.real(), sys.bounds());
    for (start, n) in [
        (0, 1),
        (1, 17),
        (15, 2),
        (123_457, 1_000),
        // 3^4 = 81 and 2^4 = 16 carries past the counters' fourth digit.
        (81 * 16 * 1_000 - 7, 3_000),
        // The last indices a u32 holds, across it into the high word, and the last the
        // CPU takes (2^53).
        (u32_end - 4_099, 4_099),
        (u32_end - 1, 1),
        (u32_end - 2_000, 4_000),
        (u32_end * 81 * 16 - 3, 3_000),
        (end - 4_099, 4_099),
        (end - 1, 1),
    ] {
        let gpu = points.run(ctx, sys.bounds(), start, n, true).unwrap();
        let mut cpu = halton.points(start, n as usize).unwrap();
        for p in cpu.chunks_mut(2) {
            for (v, b) in p.iter_mut().zip(sys.bounds()) {
                *v = b.lo + b.width() * *v;
            }
        }
        let err = max_abs_diff(&gpu, &cpu);
        assert!(err <= tol, "points {start}+{n}: {err:e} > {tol:e}");
        let g = sampler.run(ctx, &sys, start, n).unwrap();
        let c = sample_block_cpu(&sys, start, n).unwrap();
        assert_eq!(g.indices, c.indices, "sample {start}+{n}");
    }
}

/// `points` (unit-cube points, row-major) scaled to `bounds`, as the CPU's sampler does.
fn scaled(mut points: Vec<f64>, bounds: &[bkde::system::Interval]) -> Vec<f64> {
    for p in points.chunks_mut(bounds.len()) {
        for (v, b) in p.iter_mut().zip(bounds) {
            *v = b.lo + b.width() * *v;
        }
    }
    points
}

/// Every sampler's points on the GPU (`sampler.wgsl`; the Halton counters, shifted or not)
/// against the CPU's, below and across 2^32 (Sobol: up to its last index, 2^32 - 1): to
/// the points' tolerance (bit for bit at f64 on lavapipe), the walk equal to each point
/// from scratch bit for bit. A shifted coordinate within 2e-6 of the wrap may land on the
/// other side at f32 (the sampling kernel leaves such points to the host, tested below),
/// so those are left out of the f32 comparison.
#[test]
fn every_samplers_gpu_points_match_the_cpu_across_2_pow_32() {
    for ctx in gpu_reals() {
        sampler_points_case(ctx);
    }
}

fn sampler_points_case(ctx: &Arc<GpuContext>) {
    let sys = cable3();
    let bounds = sys.bounds();
    let tol = point_tol(ctx.real(), bounds);
    let top = 1u64 << 32;
    let n = 3_000u64;
    for kind in SamplerKind::ALL.iter().copied() {
        for shift in [false, true] {
            let sampler = Sampler {
                kind,
                seed: 5,
                shift,
            };
            let kernel = PointsKernel::with_sampler(ctx, 6, ctx.real(), &sampler).unwrap();
            let prepared = sampler.prepare(6).unwrap();
            let starts = match kind {
                SamplerKind::Sobol => [77, top - n],
                _ => [77, top - n / 2],
            };
            for start in starts {
                let label = format!("{} from {start}, {}", sampler.shape_key(), ctx.precision());
                let walked = kernel.run(ctx, bounds, start, n, true).unwrap();
                let direct = kernel
                    .run_with(ctx, bounds, start, n, true, PointsMethod::Direct)
                    .unwrap();
                let differ = walked
                    .iter()
                    .zip(&direct)
                    .filter(|(a, b)| a.to_bits() != b.to_bits())
                    .count();
                assert_eq!(differ, 0, "{label}: {differ} walked values differ");
                let unit = prepared.points(start, n as usize).unwrap();
                let cpu = scaled(unit.clone(), bounds);
                let mut worst: f64 = 0.0;
                let mut exact = 0;
                for ((g, c), u) in walked.iter().zip(&cpu).zip(&unit) {
                    exact += (g == c) as usize;
                    let at_wrap =
                        shift && ctx.real() == Real::F32 && !(2e-6..1.0 - 2e-6).contains(u);
                    if !at_wrap {
                        worst = worst.max((g - c).abs());
                    }
                }
                eprintln!(
                    "{label}: max abs error {worst:e}, {exact} of {} bit for bit",
                    cpu.len()
                );
                assert!(worst <= tol, "{label}: {worst:e} > {tol:e}");
            }
        }
    }
}

/// Every sampler's sampled set on the GPU is the CPU's, in the CPU's order, with the CPU's
/// states, below and across 2^32; and at f32 a shifted point at the wrap is left to the
/// host (flag 2) rather than decided on a value that may have wrapped the other way.
#[test]
fn every_samplers_gpu_sample_is_the_cpus() {
    for ctx in gpu_reals() {
        sampler_sets_case(ctx);
    }
}

fn sampler_sets_case(ctx: &Arc<GpuContext>) {
    let sys = pendulum();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let top = 1u64 << 32;
    for kind in SamplerKind::ALL.iter().copied() {
        for shift in [false, true] {
            let sampler = Sampler {
                kind,
                seed: 3,
                shift,
            };
            let ranges = match kind {
                SamplerKind::Sobol => [(0, 40_000), (top - 40_000, 40_000)],
                _ => [(0, 40_000), (top - 20_000, 40_000)],
            };
            for (start, n) in ranges {
                let g = gpu.sample_block_with(&sys, &sampler, start, n).unwrap();
                let c = sample_block_with_cpu(&sys, &sampler, start, n).unwrap();
                let label = format!("{} {start}+{n}, {}", sampler.shape_key(), ctx.precision());
                assert!(c.indices.len() > n as usize / 2, "{label}");
                assert_eq!(g.indices, c.indices, "{label}");
                assert_eq!(g.states, c.states, "{label}");
            }
        }
    }
    // A point of the shifted Monte Carlo sampler with a coordinate within 5e-7 of the wrap
    // (inside the f32 kernels' margin of 1e-6), found on the CPU.
    let sampler = Sampler {
        kind: SamplerKind::Random,
        seed: 1,
        shift: true,
    };
    let prepared = sampler.prepare(2).unwrap();
    let unit = prepared.points(0, 1 << 22).unwrap();
    let Some(at) = unit
        .chunks(2)
        .position(|p| p.iter().any(|&u| !(5e-7..1.0 - 5e-7).contains(&u)))
    else {
        panic!("no point within 5e-7 of the wrap among 2^22 (about 8 expected)");
    };
    let at = at as u64;
    let start = at.saturating_sub(100);
    let kernel = SampleKernel::with_sampler(ctx, &sys, ctx.real(), &sampler).unwrap();
    let cand = kernel
        .candidates_with(ctx, &sys, &sampler, start, 200, false)
        .unwrap();
    if ctx.real() == Real::F32 {
        let k = cand
            .offsets
            .iter()
            .position(|&o| o as u64 == at - start)
            .expect("the point at the wrap is a candidate");
        assert_eq!(
            cand.flags[k], 2,
            "the point at the wrap is left to the host"
        );
    }
    let g = kernel.run_with(ctx, &sys, &sampler, start, 200).unwrap();
    let c = sample_block_with_cpu(&sys, &sampler, start, 200).unwrap();
    assert_eq!(g.indices, c.indices);
}

#[test]
fn the_gpu_keeps_the_papers_51558_pendulum_samples_in_cpu_order() {
    for ctx in gpus() {
        papers_samples_case(ctx);
    }
}

fn papers_samples_case(ctx: &Arc<GpuContext>) {
    let sys = pendulum();
    let kernel = SampleKernel::new(ctx, &sys).unwrap();
    let cand = kernel.candidates(ctx, &sys, 0, 80_000, true).unwrap();
    assert_eq!(cand.states.len(), cand.offsets.len() * 2);
    // The scatter pass's states (the counters walked a second time) are the Halton points
    // of their offsets, to the tolerance of the points test.
    let halton = Halton::new(2).unwrap();
    let mut worst: f64 = 0.0;
    for (k, &off) in cand.offsets.iter().enumerate() {
        let u = halton.points(off as u64, 1).unwrap();
        for (c, b) in sys.bounds().iter().enumerate() {
            let exact = b.lo + b.width() * u[c];
            worst = worst.max((cand.states[2 * k + c] - exact).abs());
        }
    }
    let tol = point_tol(ctx.real(), sys.bounds());
    assert!(worst <= tol, "states off by {worst:e} > {tol:e}");
    let undecided = cand.flags.iter().filter(|&&f| f == 2).count();
    eprintln!(
        "pendulum 0..80000, {}: {} candidates, {undecided} decided on the host",
        ctx.precision(),
        cand.offsets.len()
    );
    // The f32 energy's band holds hundreds of points; the f64 one (2^-26 of it) a handful
    // at most, so the near-bound path is exercised at f32.
    if ctx.real() == Real::F32 {
        assert!(undecided > 0, "the near-bound path must be exercised");
    }
    let gpu = kernel.run(ctx, &sys, 0, 80_000).unwrap();
    let cpu = sample_block_cpu(&sys, 0, 80_000).unwrap();
    assert_eq!(gpu.indices.len(), 51_558);
    assert_eq!(gpu.indices, cpu.indices);
    // The states come from their indices in f64: the CPU's, bit for bit.
    assert_eq!(gpu.states, cpu.states);
}

#[test]
fn gpu_sampling_is_the_cpu_set_on_random_cable3_ranges() {
    let ctx = need_gpu!();
    let sys = cable3();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..3 {
        let start = rng.random_range(0..50_000_000u64);
        let count = rng.random_range(1..300_000u64);
        let g = gpu.sample_block(&sys, start, count).unwrap();
        let c = Cpu.sample_block(&sys, start, count).unwrap();
        assert_eq!(g.indices, c.indices, "block {start}+{count}");
        assert_eq!(g.states, c.states, "block {start}+{count}");
    }
    // Through the streaming sampler, an accepted-count request.
    let g = sample(&gpu, &sys, SampleRequest::Accepted(5_000), 0, &|_| {}).unwrap();
    let c = sample(&Cpu, &sys, SampleRequest::Accepted(5_000), 0, &|_| {}).unwrap();
    assert_eq!(g.indices, c.indices);
}

/// One flow step on random region states: GPU against CPU (f64); returns the max error per
/// state component, relative to the component's box width.
fn flow_error(ctx: &Arc<GpuContext>, sys: &dyn System, substeps: usize, locate: bool) -> f64 {
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let x = region_states(sys, 4096, 11);
    let integ = Integrator::new(substeps)
        .unwrap()
        .with_switch_location(locate);
    let g = gpu.flow_map(sys, &integ, &x).unwrap();
    let c = Cpu.flow_map(sys, &integ, &x).unwrap();
    box_error(sys, &g, &c)
}

/// The largest difference of two row-major state sets, per component relative to its box
/// width.
fn box_error(sys: &dyn System, a: &[f64], b: &[f64]) -> f64 {
    let d = sys.dim();
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(k, (x, y))| (x - y).abs() / sys.bounds()[k % d].width())
        .fold(0.0f64, f64::max)
}

/// f64: the CPU's operations in the CPU's order, apart from the sine's last ulp and a
/// driver's fused multiply-adds: ~1e-16 of the box per substep, 1e-13 leaves 100 times the
/// measured. f32: 20 substeps x 4 stages of f32 arithmetic, ~100 roundings of 6e-8.
#[test]
fn pendulum_flow_matches_the_cpu_at_each_precision() {
    for ctx in gpus() {
        let err = flow_error(ctx, &pendulum(), 20, true);
        eprintln!(
            "pendulum one-step relative error, {}: {err:e}",
            ctx.precision()
        );
        let tol = match ctx.real() {
            Real::F64 => 1e-13,
            Real::F32 => 1e-5,
        };
        assert!(err < tol, "{}: {err}", ctx.precision());
    }
}

/// cable3's switches: in f64 a root found from values a rounding apart lands within the
/// located time's tolerance (1e-10 of a substep), which moves the state by far less than
/// 1e-12 of the box.
#[test]
fn cable3_flow_matches_the_cpu_at_each_precision() {
    for ctx in gpus() {
        let (tol, plain_tol) = match ctx.real() {
            Real::F64 => (1e-11, 1e-12),
            Real::F32 => (1e-4, 1e-4),
        };
        let err = flow_error(ctx, &cable3(), 100, true);
        eprintln!(
            "cable3 one-step relative error, {}: {err:e}",
            ctx.precision()
        );
        assert!(err < tol, "{}: {err}", ctx.precision());
        let plain = flow_error(ctx, &cable3(), 10, false);
        eprintln!(
            "cable3 one-step relative error, no switch location, {}: {plain:e}",
            ctx.precision()
        );
        assert!(plain < plain_tol, "{}: {plain}", ctx.precision());
    }
}

/// RK8 (DOP853's twelve stages, the tableau generated from the CPU's data) on the GPU
/// against the CPU's RK8, pendulum and cable3 with switch location.
#[test]
fn rk8_flow_matches_the_cpu() {
    for ctx in gpus() {
        let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
        for (sys, substeps) in [(&pendulum() as &dyn System, 4), (&cable3(), 20)] {
            let x = region_states(sys, 2048, 12);
            let integ = Integrator::new(substeps)
                .unwrap()
                .with_method(bkde::integrate::RkMethod::Rk8);
            let g = gpu.flow_map(sys, &integ, &x).unwrap();
            let c = Cpu.flow_map(sys, &integ, &x).unwrap();
            let worst = box_error(sys, &g, &c);
            eprintln!(
                "{} RK8 one-step relative error, {}: {worst:e}",
                sys.name(),
                ctx.precision()
            );
            let tol = match ctx.real() {
                Real::F64 => 1e-11,
                Real::F32 => 1e-4,
            };
            assert!(worst < tol, "{} {}: {worst}", sys.name(), ctx.precision());
        }
    }
}

/// The forced flow map F(x, u) on QMC points over state × input: GPU against CPU (f64),
/// and the GPU's zero-input forced flow against its autonomous flow, bit for bit.
#[test]
fn forced_flow_matches_the_cpu_and_zero_input_is_the_autonomous_kernel() {
    for ctx in gpus() {
        forced_flow_case(ctx);
    }
}

fn forced_flow_case(ctx: &Arc<GpuContext>) {
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let tols = match ctx.real() {
        Real::F64 => [1e-13, 1e-11],
        Real::F32 => [1e-5, 1e-4],
    };
    for (sys, tol) in [(&pendulum() as &dyn System, tols[0]), (&cable3(), tols[1])] {
        // The same points, inputs included, on both devices.
        let (x, u, idx, raw) =
            bkde::control::sample(&gpu, sys, SampleRequest::Raw(8_000), 0).unwrap();
        let (xc, uc, idxc, rawc) =
            bkde::control::sample(&Cpu, sys, SampleRequest::Raw(8_000), 0).unwrap();
        assert_eq!((&idx, raw), (&idxc, rawc));
        assert_eq!((&x, &u), (&xc, &uc));
        let integ = Integrator::for_system(sys);
        let g = gpu.forced_flow_map(sys, &integ, &x, &u).unwrap();
        let c = Cpu.forced_flow_map(sys, &integ, &x, &u).unwrap();
        let worst = box_error(sys, &g, &c);
        eprintln!(
            "{} forced one-step relative error, {}: {worst:e}",
            sys.name(),
            ctx.precision()
        );
        // The autonomous flow's tolerances (RK over the same substeps).
        assert!(worst < tol, "{}: {worst}", sys.name());
        let zero = vec![0.0; u.len()];
        let forced0 = gpu.forced_flow_map(sys, &integ, &x, &zero).unwrap();
        let free = gpu.flow_map(sys, &integ, &x).unwrap();
        assert!(
            forced0.iter().zip(&free).all(|(a, b)| a == b),
            "{}",
            sys.name()
        );
    }
    let err = gpu
        .forced_flow_map(&pendulum(), &Integrator::new(20).unwrap(), &[0.0, 0.0], &[])
        .unwrap_err();
    assert!(matches!(err, bkde::Error::Shape { .. }), "{err}");
}

/// `[A B]` of a linear system with inputs by the Gram route on the GPU. f32 rows: their
/// rounding (~3e-8 relative) is noise that 3,000 rows average down (measured 2.8e-10 on
/// lavapipe); 1e-7 leaves room for other adapters' summation orders. f64 rows: the normal
/// equations' own rounding, cond(R) times 1e-16: 1e-11.
#[test]
fn the_gram_route_with_inputs_on_the_gpu_recovers_a_linear_system() {
    for ctx in gpus() {
        gram_route_case(ctx);
    }
}

fn gram_route_case(ctx: &Arc<GpuContext>) {
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let a = nalgebra::DMatrix::from_row_slice(2, 2, &[0.9, 0.2, -0.1, 0.8]);
    let b = nalgebra::DMatrix::from_row_slice(2, 1, &[0.5, 1.0]);
    let pairs = common::linear_input_pairs(&a, &b, 3000, 0.5);
    let gram = KdeOptions::new(Solver::Gram);
    let obs = bkde::StateObservables { dim: 2 };
    let f = bkde::control::factor_on(&gpu, &obs, &pairs, gram).unwrap();
    let k = solve(&f, gram).unwrap();
    let err = (&k.a - &a).amax().max((&k.b - &b).amax());
    eprintln!(
        "GPU gram route with inputs, {}: max error {err:e}",
        ctx.precision()
    );
    let tol = match ctx.real() {
        Real::F64 => 1e-11,
        Real::F32 => 1e-7,
    };
    assert!(err < tol, "{}: {err}", ctx.precision());
}

#[test]
fn gpu_trajectories_match_the_cpu() {
    for ctx in gpus() {
        let sys = pendulum();
        let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
        let x = region_states(&sys, 64, 3);
        let integ = Integrator::for_system(&sys);
        let g = gpu.trajectories(&sys, &integ, &x, 50).unwrap();
        let c = Cpu.trajectories(&sys, &integ, &x, 50).unwrap();
        let err = max_abs_diff(g.as_slice(), c.as_slice());
        eprintln!(
            "pendulum 50-step trajectory max abs error, {}: {err:e}",
            ctx.precision()
        );
        let tol = match ctx.real() {
            Real::F64 => 1e-12,
            Real::F32 => 1e-3,
        };
        assert!(err < tol, "{}: {err}", ctx.precision());
    }
}

fn f32_round(v: &[f64]) -> Vec<f64> {
    v.iter().map(|&x| x as f32 as f64).collect()
}

fn rel_frobenius(a: &nalgebra::DMatrix<f64>, b: &nalgebra::DMatrix<f64>) -> f64 {
    (a - b).norm() / b.norm()
}

fn stored_gram_error(ctx: &GpuContext, precision: Precision) -> f64 {
    stored_gram_error_of(ctx, precision, GramLayout::Register, 20_000, 37)
}

/// The relative error of the Gram sums of random rows in `precision`'s `Real` (f32 rows
/// are f32 values, so the reference is exact for them) against f64 sums of the same rows.
fn stored_gram_error_of(
    ctx: &GpuContext,
    precision: Precision,
    layout: GramLayout,
    n: usize,
    m: usize,
) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let round = |v: f64| match precision.real() {
        Real::F64 => v,
        Real::F32 => v as f32 as f64,
    };
    let z: Vec<f64> = (0..n * m)
        .map(|_| round(rng.random_range(-1.0..1.0)))
        .collect();
    let zf: Vec<f64> = (0..n * m)
        .map(|_| round(rng.random_range(-1.0..1.0)))
        .collect();
    let k = GramKernel::with_layout(ctx, precision, GramSource::Stored, layout).unwrap();
    let (r, q) = k.sums_stored(ctx, m, &z, &zf).unwrap();
    let zt = nalgebra::DMatrix::from_row_slice(n, m, &z);
    let zft = nalgebra::DMatrix::from_row_slice(n, m, &zf);
    let r_cpu = zt.transpose() * &zt;
    let q_cpu = zft.transpose() * &zt;
    rel_frobenius(&r, &r_cpu).max(rel_frobenius(&q, &q_cpu))
}

/// f64 sums (of f64 or of f32 rows): the order of 20,000 f64 additions, below 1e-14;
/// 48-bit double-f32 accumulators over 20000 / groups rows each, then f64: below 1e-12.
#[test]
fn stored_gram_sums_match_f64_sums_of_the_same_rows() {
    let ctx = need_gpu!();
    let mut precisions = vec![Precision::Df64];
    if ctx.summary().shader_f64 {
        precisions.splice(0..0, [Precision::F64, Precision::F32]);
    }
    for precision in precisions {
        let e = stored_gram_error(ctx, precision);
        eprintln!("stored Gram, {precision}: relative error {e:e}");
        let tol = if precision == Precision::Df64 {
            1e-12
        } else {
            1e-14
        };
        assert!(e < tol, "{precision}: {e}");
    }
}

/// The FMA-peak kernels build and run through every accumulator the adapter has (their
/// rate is `bkde bench`'s; here only that they run and refuse f64 where there is none).
#[test]
fn fma_peak_kernels_run_on_every_accumulator() {
    let ctx = need_gpu!();
    for acc in [
        bkde::backend::gpu::PeakAcc::F32,
        bkde::backend::gpu::PeakAcc::F64,
        bkde::backend::gpu::PeakAcc::Df64,
    ] {
        match bkde::backend::gpu::PeakKernel::new(ctx, acc) {
            Ok(k) => k.run(ctx, 1024).unwrap(),
            Err(e) => {
                assert!(
                    acc == bkde::backend::gpu::PeakAcc::F64 && !ctx.summary().shader_f64,
                    "{e}"
                );
            }
        }
    }
    assert_eq!(
        bkde::backend::gpu::PeakKernel::flops(1024),
        (1024u64 * 1024 * 8 * 2) as f64
    );
}

/// Both Gram layouts on random rows against f64 sums of the same rows, at widths that
/// end inside a tile and span three register tiles (so R's mirrored tiles are checked).
#[test]
fn both_gram_layouts_match_f64_across_tile_edges() {
    for ctx in gpus() {
        let precision = GramKernel::precision_for(ctx);
        for layout in [GramLayout::Register, GramLayout::OneOutput] {
            for m in [1, 17, 64, 65, 150] {
                let e = stored_gram_error_of(ctx, precision, layout, 3_001, m);
                // The accumulator's 48 or 53 bits over ~3000 products, then f64.
                assert!(e < 1e-12, "{precision} {layout:?} m = {m}: {e}");
            }
        }
    }
}

/// KDE on the pendulum with 100 RBFs (cond(R) ~ 1e18): GPU Gram against CPU Gram, and
/// the Gram solver's model from the GPU's reduction against the CPU's, with the kernels
/// at `request`. In f32 on the f32-rounded pairs (the f32 lift's `exp`, a few ulp, bounds
/// the agreement of R and Q to 1e-6); in f64 on the pairs themselves (1e-13: m_exp's last
/// ulp and the sums' order).
fn rbf_kde_case(request: GpuPrecision) {
    let Some(ctx) = gpu_at(request) else { return };
    let sys = pendulum();
    let set = sample(&Cpu, &sys, SampleRequest::Raw(20_000), 0, &|_| {}).unwrap();
    let integ = Integrator::for_system(&sys);
    let (x, fx) = match ctx.real() {
        Real::F32 => {
            let x = f32_round(&set.states);
            let fx = f32_round(&Cpu.flow_map(&sys, &integ, &x).unwrap());
            (x, fx)
        }
        Real::F64 => {
            let fx = Cpu.flow_map(&sys, &integ, &set.states).unwrap();
            (set.states.clone(), fx)
        }
    };
    let rbf = RbfDictionary::halton(&sys, 100, RbfWidth::default()).unwrap();
    let precision = ctx.precision();
    let k = GramKernel::new(ctx, precision, GramSource::gaussian_rbf(2)).unwrap();
    let (r, q) = k.sums_rbf(ctx, &rbf, &x, &fx).unwrap();
    let g_gpu = bkde::Gram::from_sums(r, q, x.len() / 2).unwrap();
    let g_cpu = gram_cpu(&rbf, &x, &fx).unwrap();
    let er = rel_frobenius(&g_gpu.r, &g_cpu.r);
    let eq = rel_frobenius(&g_gpu.q, &g_cpu.q);
    let tol = match ctx.real() {
        Real::F64 => 1e-13,
        Real::F32 => 1e-6,
    };
    assert!(er < tol && eq < tol, "{precision}: R {er}, Q {eq}");
    // The Gram solver on the GPU's reduction (its sums, factored) against the CPU's.
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let f_gpu = reduce(&gpu, &rbf, Solver::Gram, &x, &fx).unwrap();
    let f_cpu = reduce(&Cpu, &rbf, Solver::Gram, &x, &fx).unwrap();
    let a_gpu = solve(&f_gpu, KdeOptions::new(Solver::Gram)).unwrap();
    let a_cpu = solve(&f_cpu, KdeOptions::new(Solver::Gram)).unwrap();
    // What matters for the model: the one-step error of the lifted state, measured exactly
    // on the CPU's f64 factor for both matrices.
    let res = |a: &nalgebra::DMatrix<f64>| f_cpu.one_step(a).unwrap().loss;
    let (res_gpu, res_cpu) = (res(&a_gpu.a), res(&a_cpu.a));
    eprintln!(
        "RBF Gram {precision:?}: R {er:e}, Q {eq:e}; A {:e}; rank {} vs {}; \
         one-step error {res_gpu:e} vs {res_cpu:e}; rho {} vs {}; reduced by {}",
        rel_frobenius(&a_gpu.a, &a_cpu.a),
        a_gpu.diagnostics.rank,
        a_cpu.diagnostics.rank,
        a_gpu.diagnostics.spectral_radius,
        a_cpu.diagnostics.spectral_radius,
        a_gpu.diagnostics.reduction,
    );
    assert!(res_gpu < res_cpu * 1.02 + 1e-12, "{res_gpu} vs {res_cpu}");
    // And the Gram factor's own estimate of the training error of its A is the exact one
    // to 15 %. The estimate is a difference of Gram terms ~1e9 times the loss, so at
    // cond(R) ~1e18 it keeps only a digit or two, whatever the precision of the sums
    // (measured on lavapipe: 9.1 % off with f64 sums that are the CPU's to 8e-16, 0.9 % with
    // f32 rows; the CPU's factor here is Householder QR of the rows, exact).
    let own_res = a_gpu.diagnostics.train.loss;
    eprintln!(
        "own training loss: GPU factor {own_res:e}, exact {res_gpu:e}, CPU factor {:e}",
        a_cpu.diagnostics.train.loss
    );
    assert!(
        (own_res - res_gpu).abs() <= 0.15 * res_gpu,
        "{own_res} vs {res_gpu}"
    );
}

/// The exact solve through the GPU path (GPU sampling and flow map, the rows reduced in
/// f64 on the host): the pendulum with 100 RBFs at σ = 3× spacing (cond(Z) ~1e12) reaches
/// the CPU's validation MAE, within 5 %.
#[test]
fn the_exact_solve_on_the_gpu_path_reaches_the_cpus_accuracy() {
    let ctx = need_gpu!();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let mut config = bkde::experiment::edmd::EdmdConfig::new(bkde::SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(20_000);
    config.dictionary = bkde::experiment::DictionarySpec::Rbf(bkde::experiment::RbfSpec {
        width: RbfWidth::Spacing(3.0),
        ..bkde::experiment::RbfSpec::halton(100)
    });
    config.validation = bkde::experiment::Validation::Seeded { count: 64, seed: 3 };
    let g = bkde::experiment::edmd::run(&config, &Env::new(&gpu)).unwrap();
    let c = bkde::experiment::edmd::run(&config, &Env::new(&Cpu)).unwrap();
    let at = |r: &bkde::experiment::edmd::EdmdRun, t: usize| -> Vec<f64> {
        r.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t].clone()
    };
    for t in [10, 100] {
        let (eg, ec) = (at(&g, t), at(&c, t));
        eprintln!("RBF sigma 3x, step {t}: GPU path MAE {eg:?}, CPU {ec:?}");
        for (a, b) in eg.iter().zip(&ec) {
            assert!((a - b).abs() <= 0.05 * b, "step {t}: {a:e} vs {b:e}");
        }
    }
    assert_eq!(g.n_samples, c.n_samples);
    assert_eq!(g.model.diagnostics.rank, c.model.diagnostics.rank);
    // The RBF dictionary at this width is far too ill-conditioned for the normal equations:
    // the exact solve is what reaches this accuracy.
    assert!(
        c.model.diagnostics.cond_z > 1e9,
        "{:e}",
        c.model.diagnostics.cond_z
    );
}

/// The swap of a small encoder through the GPU path: pairs sampled and flowed on the GPU,
/// A_KDE by the exact solve; validation MAE within 5 % of the CPU's.
#[test]
fn the_swap_of_a_small_encoder_on_the_gpu_path_matches_the_cpu() {
    use burn::prelude::*;
    let ctx = need_gpu!();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let setup =
        bkde::experiment::Setup::new(bkde::SystemKind::Pendulum, Default::default(), None).unwrap();
    let device = Device::flex();
    device.seed(11);
    let net = bkde::encoder::Network::new(2, &[24, 24], &device).unwrap();
    let host = net.to_host().unwrap();
    let spec = bkde::experiment::Validation::Seeded { count: 48, seed: 5 };
    let truth = bkde::experiment::validation_truth(&setup, &spec, 60).unwrap();
    let mut mae = Vec::new();
    for compute in [&gpu as &dyn Compute, &Cpu] {
        let mut t = bkde::util::timings::Timings::default();
        let silent = bkde::util::progress::Silent;
        let pairs = bkde::data::qmc_pairs(
            compute,
            setup.sys.as_ref(),
            &setup.integrator,
            &Default::default(),
            SampleRequest::Raw(8_000),
            0,
            &silent,
            &mut t,
        )
        .unwrap();
        let fit = bkde::fit::fit(
            compute,
            setup.sys.as_ref(),
            &setup.integrator,
            &host,
            pairs.fit_data(),
            KdeOptions::default(),
            &silent,
            &mut t,
        )
        .unwrap();
        let m = bkde::experiment::evaluate(
            bkde::experiment::MethodKind::Kde,
            &host,
            &fit.koopman.a,
            None,
            fit.koopman.diagnostics.train.state_mse,
            bkde::experiment::Truth::autonomous(&truth),
        )
        .unwrap();
        mae.push(m.stats(bkde::fit::eval::Rollout::Reencode).mean[60].clone());
    }
    eprintln!(
        "encoder swap, MAE at step 60: GPU path {:?}, CPU {:?}",
        mae[0], mae[1]
    );
    for (a, b) in mae[0].iter().zip(&mae[1]) {
        assert!((a - b).abs() <= 0.05 * b, "{a:e} vs {b:e}");
    }
}

#[test]
fn fused_rbf_gram_gives_the_cpu_kde_model() {
    rbf_kde_case(GpuPrecision::F64);
}

#[test]
fn fused_rbf_gram_gives_the_cpu_kde_model_f32() {
    rbf_kde_case(GpuPrecision::F32);
}

#[test]
fn fused_rbf_gram_gives_the_cpu_kde_model_emulated() {
    rbf_kde_case(GpuPrecision::Df64);
}

#[test]
fn an_unknown_adapter_name_is_a_clear_error() {
    let err = GpuContext::new(&GpuOptions {
        adapter: Some("no such adapter 42".into()),
        ..Default::default()
    })
    .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("no such adapter 42"), "{msg}");
}

#[test]
fn small_adapter_limits_chunk_the_work_and_refuse_what_cannot_fit() {
    let Some(small) = gpu_with(GpuOptions {
        max_buffer_bytes: Some(1 << 16),
        ..Default::default()
    }) else {
        return;
    };
    let small = Arc::new(small);
    let sys = pendulum();
    let gpu = bkde::backend::gpu::Gpu::new(small.clone());
    // 64 KiB bindings: 4096 f64 pendulum states per chunk, 8192 f64 per Gram chunk.
    let set = sample(&gpu, &sys, SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    assert_eq!(set.len(), 51_558);
    let kernel = SampleKernel::new(&small, &sys).unwrap();
    let err = kernel
        .candidates(&small, &sys, 0, 80_000, false)
        .unwrap_err();
    assert!(
        err.to_string().contains("max_storage_buffer_binding_size"),
        "{err}"
    );
    let x = region_states(&sys, 20_000, 9);
    let integ = Integrator::for_system(&sys);
    let g = gpu.flow_map(&sys, &integ, &x).unwrap();
    let c = Cpu.flow_map(&sys, &integ, &x).unwrap();
    assert!(max_abs_diff(&g, &c) < 1e-4);
    let rbf = RbfDictionary::halton(&sys, 10, RbfWidth::default()).unwrap();
    let gg = gpu.gram(&rbf, &x, &c).unwrap();
    let gc = Cpu.gram(&rbf, &x, &c).unwrap();
    assert!(rel_frobenius(&gg.r, &gc.r) < 1e-6);
    // 100 RBFs: the partials alone (2 x 102^2 x 8 bytes) exceed 64 KiB.
    let big = RbfDictionary::halton(&sys, 100, RbfWidth::default()).unwrap();
    let err = gpu.gram(&big, &x, &c).unwrap_err();
    assert!(matches!(err, bkde::Error::OverLimit { .. }), "{err}");
}

#[test]
fn a_lost_device_gives_an_error_not_a_hang_or_a_panic() {
    let Some(ctx) = gpu_with(GpuOptions::default()) else {
        return;
    };
    let ctx = Arc::new(ctx);
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let sys = pendulum();
    let x = region_states(&sys, 1000, 1);
    let integ = Integrator::for_system(&sys);
    gpu.flow_map(&sys, &integ, &x).unwrap();
    ctx.device().destroy();
    let err = gpu.flow_map(&sys, &integ, &x).unwrap_err();
    assert!(matches!(err, bkde::Error::Gpu(_)), "{err}");
    eprintln!("after destroy: {err}");
    let err = gpu.sample_block(&sys, 0, 1000).unwrap_err();
    assert!(matches!(err, bkde::Error::Gpu(_)), "{err}");
}

/// N = 1e7 accepted samples streamed through an adapter limited to 1 MiB per buffer:
/// every device buffer is bounded by a block, none by N, and the result is the CPU's.
#[test]
fn ten_million_samples_stream_through_small_buffers() {
    let Some(small) = gpu_with(GpuOptions {
        max_buffer_bytes: Some(1 << 20),
        ..Default::default()
    }) else {
        return;
    };
    let gpu = bkde::backend::gpu::Gpu::new(Arc::new(small));
    let sys = pendulum();
    let integ = Integrator::for_system(&sys);
    let rbf = RbfDictionary::halton(&sys, 4, RbfWidth::default()).unwrap();
    let request = SampleRequest::Accepted(10_000_000);
    let t = std::time::Instant::now();
    let (g, gs) =
        bkde::sampling::stream::qmc_gram(&gpu, &sys, &integ, &rbf, request, 0, &|_| {}).unwrap();
    let gpu_s = t.elapsed().as_secs_f64();
    let (c, cs) =
        bkde::sampling::stream::qmc_gram(&Cpu, &sys, &integ, &rbf, request, 0, &|_| {}).unwrap();
    assert_eq!(g.n, 10_000_000);
    assert_eq!(gs.raw_count, cs.raw_count);
    let (er, eq) = (rel_frobenius(&g.r, &c.r), rel_frobenius(&g.q, &c.q));
    eprintln!(
        "1e7 samples ({} raw) in {gpu_s:.1} s on 1 MiB buffers: R {er:e}, Q {eq:e}",
        gs.raw_count
    );
    // f64 kernels: the CPU's states and RBF values up to m_exp's last ulp and the order of
    // the sums (see fused_rbf_gram_gives_the_cpu_kde_model); f32 ones: 1e-6.
    let tol = match gpu.context().real() {
        Real::F64 => 1e-12,
        Real::F32 => 1e-6,
    };
    assert!(er < tol && eq < tol, "R {er}, Q {eq}");
}

/// Long trajectories take several dispatches (the state carried on the device); a
/// dispatch an adapter cuts short (llvmpipe caps loops at 65,535 iterations) is an error.
#[test]
fn long_trajectories_match_and_cut_short_loops_are_errors() {
    let ctx = need_gpu!();
    let sys = pendulum();
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let x = region_states(&sys, 8, 4);
    let integ = Integrator::for_system(&sys);
    let g = gpu.trajectories(&sys, &integ, &x, 1000).unwrap();
    let c = Cpu.trajectories(&sys, &integ, &x, 1000).unwrap();
    let err = max_abs_diff(g.as_slice(), c.as_slice());
    eprintln!("pendulum 1000-step trajectories (20,000 substeps) max abs error {err:e}");
    // The damped pendulum contracts: rounding does not grow past ~1e-5 in f32, ~1e-14 in f64.
    let tol = match ctx.real() {
        Real::F64 => 1e-12,
        Real::F32 => 1e-4,
    };
    assert!(err < tol, "{err}");
    // One dt in 200,000 substeps: too long for llvmpipe's loop cap, fine on hardware.
    let huge = Integrator::new(200_000).unwrap();
    match gpu.flow_map(&sys, &huge, &x) {
        Ok(g) => {
            let c = Cpu.flow_map(&sys, &huge, &x).unwrap();
            assert!(max_abs_diff(&g, &c) < 1e-3);
        }
        Err(e) => assert!(e.to_string().contains("cut a loop short"), "{e}"),
    }
}

/// Polynomial dictionaries on the GPU path: sampled and flowed on the GPU, the rows lifted
/// on the host for the QR solve and in the shader for the Gram solver. Legendre
/// polynomials of total degree 8, and Legendre 6 with 24 Gaussian RBFs after them (the
/// shader's union lift), on 20,000 pendulum pairs reach the CPU's validation MAE within
/// 5 % with either solver (in f32 kernels, measured on lavapipe: within 0.3 % for
/// Legendre 8, 1.5 % for the union's Gram solve at step 100, the model's own error
/// dominating the f32 flow map's; the f64 kernels give the CPU's model, see
/// tests/gpu_exact.rs). And RK8 pairs on the GPU.
#[test]
fn polynomials_and_their_unions_on_the_gpu_path_reach_the_cpus_accuracy() {
    use bkde::experiment::edmd::{self, EdmdConfig};
    use bkde::experiment::{DictionarySpec, RbfSpec};
    use bkde::observables::polynomial::PolynomialSpec;
    let Some(ctx) = gpu_at(GpuPrecision::F32) else {
        return;
    };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let mut config = EdmdConfig::new(bkde::SystemKind::Pendulum);
    config.samples = SampleRequest::Raw(20_000);
    config.validation = bkde::experiment::Validation::Seeded { count: 32, seed: 5 };
    let dictionaries = [
        (
            "Legendre 8",
            DictionarySpec::Polynomial(PolynomialSpec::legendre(8)),
        ),
        (
            "Legendre 6 + 24 RBFs",
            DictionarySpec::Union(vec![
                DictionarySpec::Polynomial(PolynomialSpec::legendre(6)),
                DictionarySpec::Rbf(RbfSpec::halton(24)),
            ]),
        ),
    ];
    for (name, dictionary) in dictionaries {
        config.dictionary = dictionary;
        // The QR solve (rows lifted on the host), then the paper's Gram solver (the GPU
        // sums the observables it lifts in the shader, z_lift.wgsl).
        for solver in [Solver::Qr, Solver::Gram] {
            config.kde = bkde::KdeOptions::new(solver);
            let g = edmd::run(&config, &Env::new(&gpu)).unwrap();
            let c = edmd::run(&config, &Env::new(&Cpu)).unwrap();
            for t in [1, 10, 100] {
                let eg = &g.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t];
                let ec = &c.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t];
                eprintln!("{name}, {solver}, step {t}: GPU path {eg:?}, CPU {ec:?}");
                for (a, b) in eg.iter().zip(ec) {
                    assert!(
                        (a - b).abs() <= 0.05 * b,
                        "{name}, {solver}, step {t}: {a:e} vs {b:e}"
                    );
                }
            }
        }
    }
    // RK8 pairs on the GPU: the CPU's model.
    config.integrator = bkde::integrate::RkMethod::Rk8;
    config.kde = bkde::KdeOptions::new(Solver::Qr);
    let g = edmd::run(&config, &Env::new(&gpu)).unwrap();
    let c = edmd::run(&config, &Env::new(&Cpu)).unwrap();
    let eg = &g.method.stats(bkde::fit::eval::Rollout::Reencode).mean[10];
    let ec = &c.method.stats(bkde::fit::eval::Rollout::Reencode).mean[10];
    eprintln!("RK8 pairs, step 10: GPU path {eg:?}, CPU {ec:?}");
    for (a, b) in eg.iter().zip(ec) {
        assert!((a - b).abs() <= 0.05 * b, "RK8, step 10: {a:e} vs {b:e}");
    }
}

/// Switch observables on the GPU path (the default integrals 9 × 1; cable3 sampled and
/// flowed on the GPU, the Gram solver's sums lifted in the shader, the system's WGSL piece
/// drifting each row once) reach the CPU's validation MAE within 5 % (measured on
/// lavapipe: within 0.1 %), with either solver.
#[test]
fn switch_observables_on_the_gpu_path_reach_the_cpus_accuracy() {
    use bkde::experiment::edmd::{self, EdmdConfig};
    use bkde::experiment::{DictionaryKind, DictionarySpec, RbfSpec};
    // The f32 kernels (the f64 ones give the CPU's model: tests/gpu_exact.rs).
    let Some(ctx) = gpu_at(GpuPrecision::F32) else {
        return;
    };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let mut config = EdmdConfig::new(bkde::SystemKind::Cable3);
    config.samples = SampleRequest::Raw(200_000);
    config.validation = bkde::experiment::Validation::Seeded { count: 16, seed: 5 };
    config.steps = Some(10);
    config.dictionary = DictionarySpec::of_kind(
        DictionaryKind::LegendreSwitch,
        RbfSpec::halton(1),
        bkde::observables::polynomial::PolynomialSpec::legendre(2),
    );
    for solver in [Solver::Qr, Solver::Gram] {
        config.kde = bkde::KdeOptions::new(solver);
        let g = edmd::run(&config, &Env::new(&gpu)).unwrap();
        let c = edmd::run(&config, &Env::new(&Cpu)).unwrap();
        for t in [1, 10] {
            let eg = &g.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t];
            let ec = &c.method.stats(bkde::fit::eval::Rollout::Reencode).mean[t];
            eprintln!("switch integrals 9x1, {solver}, step {t}: GPU path {eg:?}, CPU {ec:?}");
            for (a, b) in eg.iter().zip(ec).take(3) {
                assert!(
                    (a - b).abs() <= 0.05 * b,
                    "{solver}, step {t}: {a:e} vs {b:e}"
                );
            }
        }
    }
}

/// Every dictionary the Gram kernel lifts in the shader, against the CPU's f64 Gram sums of
/// the same pairs (f32-rounded for the f32 kernels): Gaussian and thin-plate RBFs, Legendre and Chebyshev
/// polynomials, the trigonometric family of an angle, unions of polynomials and RBFs, and
/// cable3's switch observables (its own WGSL piece drifts the state), on the pendulum (2-D)
/// and cable3 (6-D); the last part's block alone as well as the whole matrix. The f32 lift
/// is the error: each observable is a product of `d` factors, each off by its recurrence's
/// rounding (a few ulp per degree, ~1e-6 relative at degree 10), the Taylor sine and cosine
/// (1 ulp, growing one ulp a multiple of the angle), `log` (3 ulp) or, for the switch
/// observables, a cable's stretch `|P − P_i| − L0`, which loses digits to cancellation.
/// So the sums agree to `TOL` = 2e-6 in the Frobenius norm: five times the largest
/// measured on lavapipe (3.9e-7, the switch block; 1.9e-7 for Legendre degree 10), for
/// adapters whose `exp`, `log` and `sqrt` are a few ulp coarser. In f64 every value is the
/// CPU's up to the elementary functions' last ulp and fused multiply-adds, and the sums'
/// order: `TOL_F64` = 1e-12 (the switch block's cancellation amplifies a rounding of the
/// stretch by its ~1e2 ratio to the block's size).
#[test]
fn every_shader_lift_matches_the_cpu_lift() {
    for ctx in gpus() {
        shader_lifts_case(ctx);
    }
}

fn shader_lifts_case(ctx: &Arc<GpuContext>) {
    use bkde::observables::dictionary::Dictionary;
    use bkde::observables::polynomial::{PolyBasis, PolynomialDictionary, PolynomialSpec};
    use bkde::observables::{RbfKernel, ShaderLiftKind};
    use bkde::Observables;
    const TOL_F64: f64 = 1e-12;
    let tol = match ctx.real() {
        Real::F64 => TOL_F64,
        Real::F32 => 2e-6,
    };
    let (p, c) = (pendulum(), cable3());
    let legendre = |degree| PolynomialSpec::legendre(degree);
    let chebyshev = |degree| PolynomialSpec {
        basis: PolyBasis::Chebyshev,
        ..legendre(degree)
    };
    let poly = |sys: &dyn System, spec| {
        Box::new(PolynomialDictionary::new(sys.bounds(), spec).unwrap()) as Box<dyn Observables>
    };
    let rbf = |sys: &dyn System, count, kernel| {
        Box::new(
            RbfDictionary::halton(sys, count, RbfWidth::default())
                .unwrap()
                .with_kernel(kernel),
        ) as Box<dyn Observables>
    };
    // A union's parts as the dictionary's own: the shader sends each column to its part.
    let union = |sys: &dyn System, spec, count, kernel| {
        let rbf = RbfDictionary::halton(sys, count, RbfWidth::default())
            .unwrap()
            .with_kernel(kernel);
        let poly = PolynomialDictionary::new(sys.bounds(), spec).unwrap();
        Box::new(
            Dictionary::union(vec![Dictionary::Polynomial(poly), Dictionary::Rbf(rbf)]).unwrap(),
        ) as Box<dyn Observables>
    };
    // Switch observables, evaluated by the system's own WGSL piece.
    use bkde::observables::switching::SwitchForm::{Integrals, Values};
    let switch = |sys: &dyn System, times, degree, form| {
        let poly = PolynomialDictionary::new(sys.bounds(), legendre(2)).unwrap();
        let switch = bkde::observables::switching::SwitchDictionary::new(
            sys,
            bkde::observables::switching::SwitchSpec {
                times,
                degree,
                form,
            },
        )
        .unwrap();
        Box::new(
            Dictionary::union(vec![
                Dictionary::Polynomial(poly),
                Dictionary::Switch(switch),
            ])
            .unwrap(),
        ) as Box<dyn Observables>
    };
    let cases: Vec<(&str, &dyn System, Box<dyn Observables>)> = vec![
        ("thin-plate 60", &p, rbf(&p, 60, RbfKernel::ThinPlate)),
        (
            "thin-plate 40, cable3",
            &c,
            rbf(&c, 40, RbfKernel::ThinPlate),
        ),
        ("legendre 10", &p, poly(&p, legendre(10))),
        ("chebyshev 10", &p, poly(&p, chebyshev(10))),
        (
            "legendre 10, angle 0",
            &p,
            poly(&p, legendre(10).with_angles(&[0]).unwrap()),
        ),
        ("legendre 3, cable3", &c, poly(&c, legendre(3))),
        (
            "legendre 6 + 24 gaussians",
            &p,
            union(&p, legendre(6), 24, RbfKernel::Gaussian),
        ),
        (
            "chebyshev 5, angle 0 + 30 thin-plate",
            &p,
            union(
                &p,
                chebyshev(5).with_angles(&[0]).unwrap(),
                30,
                RbfKernel::ThinPlate,
            ),
        ),
        (
            "legendre 2 + 40 gaussians, cable3",
            &c,
            union(&c, legendre(2), 40, RbfKernel::Gaussian),
        ),
        (
            "legendre 2 + switch values 5x1, cable3",
            &c,
            switch(&c, 5, 1, Values),
        ),
        (
            "legendre 2 + switch values 3x2, cable3",
            &c,
            switch(&c, 3, 2, Values),
        ),
        (
            "legendre 2 + switch values 2x0, cable3",
            &c,
            switch(&c, 2, 0, Values),
        ),
        (
            "legendre 2 + switch integrals 5x1, cable3",
            &c,
            switch(&c, 5, 1, Integrals),
        ),
        (
            "legendre 2 + switch integrals 9x2, cable3",
            &c,
            switch(&c, 9, 2, Integrals),
        ),
        (
            "legendre 2 + switch integrals 2x0, cable3",
            &c,
            switch(&c, 2, 0, Integrals),
        ),
    ];
    let precision = GramKernel::precision_for(ctx);
    let mut worst = 0.0f64;
    for (name, sys, dict) in cases {
        let lift = dict.shader_lift().expect("a shader lift");
        let round = |v: Vec<f64>| match ctx.real() {
            Real::F64 => v,
            Real::F32 => f32_round(&v),
        };
        let x = round(region_states(sys, 4_000, 21));
        let fx = round(Cpu.flow_map(sys, &Integrator::for_system(sys), &x).unwrap());
        let kind: ShaderLiftKind = lift.kind();
        let k = GramKernel::new(
            ctx,
            precision,
            GramSource::Lift {
                dim: sys.dim(),
                kind,
            },
        )
        .unwrap();
        let (r, q) = k.sums_lift(ctx, &lift, &x, &fx).unwrap();
        let g = gram_cpu(dict.as_ref(), &x, &fx).unwrap();
        let n = (x.len() / sys.dim()) as f64;
        let (r, q) = (r / n, q / n);
        let (er, eq) = (rel_frobenius(&r, &g.r), rel_frobenius(&q, &g.q));
        // The last part's own block too: small observables (switch observables ~1e-2)
        // would hide in the norm of the whole matrix.
        let t = lift.parts().last().map_or(0, |p| p.count());
        let o = dict.dim() - t;
        let block = |a: &nalgebra::DMatrix<f64>| a.view((o, o), (t, t)).into_owned();
        let (br, bq) = (
            rel_frobenius(&block(&r), &block(&g.r)),
            rel_frobenius(&block(&q), &block(&g.q)),
        );
        eprintln!(
            "{name} ({} observables, {}): R {er:.2e}, Q {eq:.2e}; last part's block R {br:.2e}, Q {bq:.2e}",
            dict.dim(),
            ctx.precision()
        );
        assert!(er < tol && eq < tol, "{name}: R {er:e}, Q {eq:e}");
        assert!(
            br < tol && bq < tol,
            "{name}, last part: R {br:e}, Q {bq:e}"
        );
        worst = worst.max(er).max(eq).max(br).max(bq);
    }
    eprintln!(
        "{}: largest relative difference {worst:.2e} (tolerance {tol:e})",
        ctx.precision()
    );
}

/// A kernel built for one lift refuses another's data rather than reading it wrongly.
#[test]
fn a_gram_kernel_refuses_a_lift_of_another_kind() {
    let ctx = need_gpu!();
    let p = pendulum();
    let poly = bkde::observables::polynomial::PolynomialDictionary::new(
        p.bounds(),
        bkde::observables::polynomial::PolynomialSpec::legendre(4),
    )
    .unwrap();
    let k = GramKernel::new(
        ctx,
        GramKernel::precision_for(ctx),
        GramSource::gaussian_rbf(2),
    )
    .unwrap();
    let x = vec![0.1; 20];
    let err = k
        .sums_lift(ctx, &poly.shader_lift().unwrap(), &x, &x)
        .unwrap_err()
        .to_string();
    assert!(err.contains("Polynomial"), "{err}");
}

/// A shard computed on the GPU at f64 merges with shards computed on the CPU into the
/// CPU's one-process fit (to 1e-12 relative in `A` at cond(Z) = 2e4: the f64 kernels' flow
/// map rounds otherwise than the CPU's); an f32 shard, or a GPU's Gram sums beside the
/// CPU's QR (`--solver gram`), is refused, naming why.
#[test]
fn gpu_shards_merge_with_cpu_shards_at_f64_and_others_are_refused() {
    use bkde::experiment::edmd::{fit_model, fit_model_with, EdmdConfig};
    use bkde::experiment::shard::{edmd_shard, merged};
    use bkde::experiment::{DictionarySpec, Env, RbfSpec};
    use bkde::kde::factor_file::{FactorFile, ShardSpec};
    let Some(f64_ctx) = common::gpu_at(bkde::backend::gpu::GpuPrecision::F64) else {
        return common::skip_message("no GPU adapter with f64: GPU shards not compared");
    };
    let mut config = EdmdConfig::new("pendulum".parse::<bkde::system::SystemSpec>().unwrap());
    config.samples = bkde::sampling::SampleRequest::Raw(6_000);
    let mut rbf = RbfSpec::halton(12);
    rbf.width = RbfWidth::Spacing(2.0);
    config.dictionary = DictionarySpec::Rbf(rbf);
    let gpu = bkde::backend::gpu::Gpu::new(f64_ctx.clone());
    let shard = |c: &EdmdConfig, k, on: &dyn Compute| {
        let spec = ShardSpec::new(k, 3).unwrap();
        (
            format!("shard {k}"),
            edmd_shard(c, spec, &Env::new(on), None).unwrap(),
        )
    };
    let files = vec![
        shard(&config, 0, &Cpu),
        shard(&config, 1, &gpu),
        shard(&config, 2, &Cpu),
    ];
    let file = FactorFile::merge_all(files).unwrap();
    let m = merged(&config, &file, "merged", 0.0).unwrap();
    let one = fit_model(&config, &Env::new(&Cpu)).unwrap();
    let fit = fit_model_with(&config, &Env::new(&Cpu), Some(&m)).unwrap();
    let d = (&fit.model.a - &one.model.a).abs().max() / one.model.a.abs().max();
    eprintln!("a GPU f64 shard among CPU shards: A within {d:e}");
    assert!(d <= 1e-12, "{d:e}");
    if let Some(f32_ctx) = common::gpu_at(bkde::backend::gpu::GpuPrecision::F32) {
        let gpu32 = bkde::backend::gpu::Gpu::new(f32_ctx.clone());
        let files = vec![shard(&config, 0, &Cpu), shard(&config, 1, &gpu32)];
        let err = FactorFile::merge_all(files).unwrap_err().to_string();
        assert!(err.contains("precision"), "{err}");
    }
    let mut gram = config.clone();
    gram.kde.solver = bkde::kde::Solver::Gram;
    let files = vec![shard(&gram, 0, &Cpu), shard(&gram, 1, &gpu)];
    let err = FactorFile::merge_all(files).unwrap_err().to_string();
    assert!(err.contains("reduction"), "{err}");
}
