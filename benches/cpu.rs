//! CPU throughput across sample counts: Halton points, the flow map, the Gram reduction.
//! GPU benches join these in the GPU issue; `cargo bench --bench cpu` runs them.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

use bkde::kde::gram_cpu;
use bkde::qmc::Halton;
use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, System};
use bkde::{Cpu, Integrator, RbfDictionary, RbfWidth};

fn halton_6d(c: &mut Criterion) {
    let mut g = c.benchmark_group("halton_6d");
    let h = Halton::new(6).unwrap();
    for n in [1_000usize, 100_000, 1_000_000] {
        let mut out = vec![0.0; n * 6];
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| h.fill(0, &mut out).unwrap())
        });
    }
    g.finish();
}

fn flow_cable3(c: &mut Criterion) {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let mut g = c.benchmark_group("flow_cable3_10_substeps");
    g.sample_size(10);
    let integ = Integrator::new(10).unwrap();
    for n in [1_000u64, 100_000] {
        let set = sample(&Cpu, &sys, SampleRequest::Accepted(n), 0, &|_| {}).unwrap();
        // Throughput in state-steps (one dt of one state) per second.
        g.throughput(Throughput::Elements(n));
        g.bench_with_input(BenchmarkId::from_parameter(n), &set.states, |b, x| {
            b.iter(|| integ.flow_map(&sys, x).unwrap())
        });
    }
    g.finish();
}

fn gram_rbf(c: &mut Criterion) {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let mut g = c.benchmark_group("gram_rbf_cable3");
    g.sample_size(10);
    for (n, m) in [(10_000u64, 100usize), (100_000, 100), (20_000, 500)] {
        let dict = RbfDictionary::halton(&sys, m, RbfWidth::default()).unwrap();
        let set = sample(&Cpu, &sys, SampleRequest::Accepted(n), 0, &|_| {}).unwrap();
        let fx: Vec<f64> = set.states.iter().map(|v| 0.99 * v).collect();
        let cols = (m + sys.dim()) as u64;
        // Two m x m products per sample (R and Q), 2 flops per multiply-add.
        g.throughput(Throughput::Elements(4 * n * cols * cols));
        g.bench_with_input(BenchmarkId::new(format!("m{}", cols), n), &n, |b, _| {
            b.iter(|| gram_cpu(&dict, &set.states, &fx).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, halton_6d, flow_cable3, gram_rbf);
criterion_main!(benches);
