//! Throughput across sample counts, CPU and GPU side by side: Halton points, the flow map,
//! the reductions of the two solvers (Gram sums, the streamed QR). `cargo bench --bench throughput`; the GPU rows appear where wgpu
//! finds an adapter (any, software ones included). Sizes run from 1e3 to
//! `BKDE_BENCH_MAX_N` (default 1e6; 1e7 on a real GPU).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use bkde::compute::reduce;
use bkde::cpu::gram as gram_cpu;
use bkde::gpu::{Gpu, GpuContext, GramKernel, GramPrecision, GramSource, PointsKernel};
use bkde::kde::Solver;
use bkde::qmc::Halton;
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, System};
use bkde::{Compute, Cpu, Integrator, Observables, RbfDictionary, RbfWidth};
use std::sync::{Arc, OnceLock};

fn sizes() -> Vec<u64> {
    let max: u64 = std::env::var("BKDE_BENCH_MAX_N")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .map_or(1_000_000, |v| v as u64);
    (3..=7)
        .map(|e| 10u64.pow(e))
        .filter(|&n| n <= max)
        .collect()
}

fn gpu() -> Option<&'static Gpu> {
    static GPU: OnceLock<Option<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| match GpuContext::new(&Default::default()) {
        Ok(ctx) => {
            eprintln!("GPU benches on {}", ctx.summary());
            Some(Gpu::new(Arc::new(ctx)))
        }
        Err(e) => {
            eprintln!("no GPU benches: {e}");
            None
        }
    })
    .as_ref()
}

fn cable3() -> Cable3 {
    Cable3::new(Cable3Params::default()).unwrap()
}

/// Accepted cable3 states, the largest set once (prefixes for smaller N).
fn states() -> &'static [f64] {
    static SET: OnceLock<Vec<f64>> = OnceLock::new();
    SET.get_or_init(|| {
        let n = *sizes().last().unwrap();
        sample(&Cpu, &cable3(), SampleRequest::Accepted(n), 0, &|_| {})
            .unwrap()
            .states
    })
}

fn halton_6d(c: &mut Criterion) {
    let mut g = c.benchmark_group("halton_6d");
    g.sample_size(10);
    let h = Halton::new(6).unwrap();
    let sys = cable3();
    for n in sizes() {
        g.throughput(Throughput::Elements(n));
        let mut out = vec![0.0; n as usize * 6];
        g.bench_with_input(BenchmarkId::new("cpu", n), &n, |b, _| {
            b.iter(|| h.fill(0, &mut out).unwrap())
        });
        if let Some(gpu) = gpu() {
            let k = PointsKernel::new(gpu.context(), 6).unwrap();
            // Generation on the device; the points stay there.
            g.bench_with_input(BenchmarkId::new("gpu", n), &n, |b, &n| {
                b.iter(|| k.run(gpu.context(), sys.bounds(), 0, n, false).unwrap())
            });
        }
    }
    g.finish();
}

fn flow_cable3(c: &mut Criterion) {
    let sys = cable3();
    let mut g = c.benchmark_group("flow_cable3_10_substeps");
    g.sample_size(10);
    let integ = Integrator::new(10).unwrap();
    for n in sizes() {
        let x = &states()[..n as usize * 6];
        // Throughput in state-steps (one dt of one state, 10 RK4 substeps) per second.
        g.throughput(Throughput::Elements(n));
        g.bench_with_input(BenchmarkId::new("cpu", n), &n, |b, _| {
            b.iter(|| integ.flow_map(&sys, x).unwrap())
        });
        if let Some(gpu) = gpu() {
            g.bench_with_input(BenchmarkId::new("gpu", n), &n, |b, _| {
                b.iter(|| gpu.flow_map(&sys, &integ, x).unwrap())
            });
        }
    }
    g.finish();
}

fn gram_rbf(c: &mut Criterion) {
    let sys = cable3();
    let mut g = c.benchmark_group("gram_rbf_cable3");
    g.sample_size(10);
    for count in [100usize, 500] {
        let dict = RbfDictionary::halton(&sys, count, RbfWidth::default()).unwrap();
        let cols = dict.dim() as u64;
        for n in sizes() {
            // 506 columns cost 25x more per row: stop at 1e5 on the CPU.
            if cols > 200 && n > 100_000 {
                continue;
            }
            let x = &states()[..n as usize * 6];
            let fx: Vec<f64> = x.iter().map(|v| 0.99 * v).collect();
            // Two m x m products per sample (R and Q), 2 flops per multiply-add.
            g.throughput(Throughput::Elements(4 * n * cols * cols));
            g.bench_with_input(BenchmarkId::new(format!("cpu/m{cols}"), n), &n, |b, _| {
                b.iter(|| gram_cpu(&dict, x, &fx).unwrap())
            });
            if let Some(gpu) = gpu() {
                let ctx = gpu.context();
                let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                let f32s: Vec<f32> = fx.iter().map(|&v| v as f32).collect();
                let mut precisions = vec![GramPrecision::EmulatedF64];
                if ctx.summary().gram_f64 {
                    precisions.push(GramPrecision::F64);
                }
                for p in precisions {
                    let k = GramKernel::new(ctx, p, GramSource::Rbf { dim: 6 }).unwrap();
                    let id = format!("gpu-{p:?}/m{cols}");
                    g.bench_with_input(BenchmarkId::new(id, n), &n, |b, _| {
                        b.iter(|| k.sums_rbf(ctx, &dict, &x32, &f32s).unwrap())
                    });
                }
            }
        }
    }
    g.finish();
}

fn qr_rbf(c: &mut Criterion) {
    let sys = cable3();
    let mut g = c.benchmark_group("qr_rbf_cable3");
    g.sample_size(10);
    for count in [100usize, 500] {
        let dict = RbfDictionary::halton(&sys, count, RbfWidth::default()).unwrap();
        let cols = dict.dim() as u64;
        for n in sizes() {
            if cols > 200 && n > 100_000 {
                continue;
            }
            let x = &states()[..n as usize * 6];
            let fx: Vec<f64> = x.iter().map(|v| 0.99 * v).collect();
            // A Householder QR of N x 2m: 2 N (2m)^2 flops.
            g.throughput(Throughput::Elements(8 * n * cols * cols));
            g.bench_with_input(BenchmarkId::new(format!("cpu/m{cols}"), n), &n, |b, _| {
                b.iter(|| reduce(&Cpu, &dict, Solver::Qr, x, &fx).unwrap())
            });
        }
    }
    g.finish();
}

/// The dense factorisations behind the exact solve, faer (what bkde uses, sequential) against
/// nalgebra on the same matrices: the QR of one leaf block of rows, and the SVD of `T`.
fn dense_factorisations(c: &mut Criterion) {
    use bkde::kde::{Decomposition, QrReducer};
    let mut g = c.benchmark_group("dense_factorisations");
    g.sample_size(10);
    for m in [102usize, 506] {
        let rows = 4096;
        let w = 2 * m;
        // Smooth, full-rank rows (the values do not change the flop count).
        let data: Vec<f64> = (0..rows * w)
            .map(|k| ((k % 977) as f64 * 0.37).sin() + ((k / w) as f64 * 1e-3).cos())
            .collect();
        let (z, zf): (Vec<f64>, Vec<f64>) = {
            let mut z = Vec::with_capacity(rows * m);
            let mut zf = Vec::with_capacity(rows * m);
            for r in data.chunks_exact(w) {
                z.extend_from_slice(&r[..m]);
                zf.extend_from_slice(&r[m..]);
            }
            (z, zf)
        };
        g.throughput(Throughput::Elements((2 * rows * w * w) as u64));
        g.bench_function(BenchmarkId::new(format!("qr_faer/{rows}x{w}"), m), |b| {
            b.iter(|| {
                let mut r = QrReducer::new(m, 1, rows).unwrap();
                r.push(&z, &zf).unwrap();
                r.finish().unwrap()
            })
        });
        let a = nalgebra::DMatrix::from_row_slice(rows, w, &data);
        g.bench_function(
            BenchmarkId::new(format!("qr_nalgebra/{rows}x{w}"), m),
            |b| b.iter(|| a.clone().qr().r()),
        );
        let mut red = QrReducer::new(m, 1, rows).unwrap();
        red.push(&z, &zf).unwrap();
        let factor = red.finish().unwrap();
        let t = factor.t().into_owned();
        g.throughput(Throughput::Elements(1));
        g.bench_function(BenchmarkId::new(format!("svd_faer/{m}x{m}"), m), |b| {
            b.iter(|| Decomposition::new(&factor, Solver::Qr).unwrap())
        });
        g.bench_function(BenchmarkId::new(format!("svd_nalgebra/{m}x{m}"), m), |b| {
            b.iter(|| t.clone().svd(true, true))
        });
    }
    g.finish();
}

/// One training epoch of the paper's shapes on the native CPU trainer (Table I: 51,558
/// pendulum pairs, 2 -> 100 -> 100 -> 100, batch 1024; Table II: 36,074 cable3 pairs,
/// 6 -> 100 -> 100 -> 100 -> 500, batch 4096).
fn train_epoch(c: &mut Criterion) {
    let mut group = c.benchmark_group("train_epoch");
    group.sample_size(10);
    for s in bkde::bench::fixtures::table_shapes() {
        let (name, n) = (s.name, s.n);
        let mut epoch = bkde::bench::fixtures::BenchEpoch::new(s.d, s.hidden, n, s.batch).unwrap();
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(BenchmarkId::new("native", name), |b| {
            b.iter(|| epoch.run().unwrap())
        });
    }
    group.finish();
}

/// One evaluation of the variable-projection objective and its gradient (lift, exact QR
/// solve, f64 backward pass) at the paper's shapes.
fn varpro_eval(c: &mut Criterion) {
    let mut group = c.benchmark_group("varpro_eval");
    group.sample_size(10);
    for s in bkde::bench::fixtures::table_shapes() {
        let (name, n) = (s.name, s.n);
        let eval = bkde::bench::fixtures::BenchEval::new(s.d, s.hidden, n).unwrap();
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(BenchmarkId::new("state", name), |b| {
            b.iter(|| eval.run().unwrap())
        });
    }
    group.finish();
}

/// One step of `bkde control`'s MPC (condensed QP of horizon 20, clarabel) at the pendulum
/// and cable3 shapes.
fn mpc_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("mpc_step_h20");
    for (name, m, d, p) in [
        ("pendulum_m102_p1", 102, 2, 1),
        ("cable3_m506_p3", 506, 6, 3),
    ] {
        let step = bkde::bench::fixtures::BenchMpc::new(m, d, p, 20).unwrap();
        group.bench_function(name, |b| b.iter(|| step.run().unwrap()));
    }
    group.finish();
}

criterion_group!(
    benches,
    halton_6d,
    flow_cable3,
    gram_rbf,
    qr_rbf,
    dense_factorisations,
    train_epoch,
    varpro_eval,
    mpc_step
);
criterion_main!(benches);
