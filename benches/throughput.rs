//! Throughput across sample counts, CPU and GPU side by side, with criterion's statistics:
//! exactly the cases `bkde bench` measures (`bkde::bench::cases`: Halton points, sampling,
//! the flow map, both solvers' reductions, the solves, the training epochs, variable
//! projection, the MPC step), one criterion group per case name and a `BenchmarkId` of
//! device and N. Plus `dense_factorisations`, the comparison behind the choice of faer
//! over nalgebra, which `bkde bench` does not repeat.
//!
//! `cargo bench --bench throughput`; the GPU rows appear where wgpu finds an adapter (any,
//! software ones included). Sizes run from 1e3 to `BKDE_BENCH_MAX_N` (default 1e6); the
//! GPU's training epochs are left to `bkde bench` (on a software adapter they take
//! minutes).

use std::collections::BTreeMap;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use bkde::backend::gpu::{Gpu, GpuContext};
use bkde::bench::{cases, BenchConfig, Inputs};
use bkde::kde::Solver;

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

fn gpu() -> Option<Gpu> {
    match GpuContext::new(&Default::default()) {
        Ok(ctx) => {
            eprintln!("GPU benches on {}", ctx.summary());
            Some(Gpu::new(Arc::new(ctx)))
        }
        Err(e) => {
            eprintln!("no GPU benches: {e}");
            None
        }
    }
}

/// Every case of `bkde bench`, grouped by name.
fn bench_cases(c: &mut Criterion) {
    let config = BenchConfig {
        sizes: sizes(),
        ..Default::default()
    };
    let gpu = gpu();
    let inputs = Inputs::new(&config, gpu.as_ref()).expect("bench inputs");
    let mut groups: BTreeMap<String, Vec<bkde::bench::Case<'_>>> = BTreeMap::new();
    for case in cases(&config, &inputs, true, gpu.as_ref()).expect("bench cases") {
        groups.entry(case.kernel.clone()).or_default().push(case);
    }
    for (name, cases) in groups {
        let mut g = c.benchmark_group(name);
        g.sample_size(10);
        for mut case in cases {
            g.throughput(Throughput::Elements(case.unit.elements(case.work)));
            let run = &mut case.run;
            g.bench_function(BenchmarkId::new(&case.device, case.n), |b| {
                b.iter(|| run().expect("a bench case"))
            });
        }
        g.finish();
    }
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

criterion_group!(benches, bench_cases, dense_factorisations);
criterion_main!(benches);
