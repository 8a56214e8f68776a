//! The f64 elementary functions of `shaders/math_f64.wgsl` on the GPU against the host's
//! libm (Rust's `f64` methods): the largest error in ulps of the libm value over wide ranges
//! (and where each function is hardest: near the multiples of pi/2, near 1 for the
//! logarithms, across exp's over- and underflow), and the special values exactly. libm is
//! itself within an ulp (glibc: below 1 ulp, mostly correctly rounded), so a bound of `b`
//! ulps against it means at most `b + 1` against the exact value. Runs on whatever adapter
//! has `SHADER_F64` (lavapipe in CI).

mod common;

use bkde::backend::gpu::{shader, GpuContext, Real};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const WG: u32 = 64;

/// `f(x)` or `f(x, y)` over `args` (pairs) on the GPU.
fn eval(ctx: &GpuContext, call: &str, args: &[(f64, f64)]) -> Vec<f64> {
    let src = shader::compose(
        Real::F64,
        &[(
            "probe",
            &format!(
                "@group(0) @binding(0) var<storage, read> args: array<f64>;\n\
                 @group(0) @binding(1) var<storage, read_write> out: array<f64>;\n\
                 @compute @workgroup_size({WG})\n\
                 fn probe(@builtin(global_invocation_id) gid: vec3<u32>, \
                 @builtin(num_workgroups) nwg: vec3<u32>) {{\n\
                 let i = gid.x + gid.y * nwg.x * {WG}u;\n\
                 if (i >= arrayLength(&out)) {{ return; }}\n\
                 let x = args[2u * i];\n\
                 let y = args[2u * i + 1u];\n\
                 out[i] = {call};\n}}\n"
            ),
        )],
    );
    let device = ctx.device();
    let module = shader::module(ctx, call, &src).unwrap();
    let storage = |binding, read_only| wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    };
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: None,
        entries: &[storage(0, true), storage(1, false)],
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: None,
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(call),
        layout: Some(&pipeline_layout),
        module: &module,
        entry_point: Some("probe"),
        compilation_options: Default::default(),
        cache: None,
    });
    let flat: Vec<f64> = args.iter().flat_map(|&(x, y)| [x, y]).collect();
    let input = ctx.real_buffer("probe args", Real::F64, &flat).unwrap();
    let output = ctx.storage_buffer("probe out", args.len() as u64 * 8, true);
    let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &layout,
        entries: &[
            wgpu::BindGroupEntry {
                binding: 0,
                resource: input.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: output.as_entire_binding(),
            },
        ],
    });
    let mut enc = ctx.encoder("probe");
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        let groups = (args.len() as u64).div_ceil(WG as u64);
        let (gx, gy) = ctx.grid(groups).unwrap();
        pass.dispatch_workgroups(gx, gy, 1);
    }
    ctx.read_back_real(enc, &output, Real::F64, args.len())
        .unwrap()
}

/// The distance between `a` and the reference `r` in units of the spacing of doubles at
/// `r` (subnormal spacing below the normal range); 0 when both are the same special value.
fn ulps(a: f64, r: f64) -> f64 {
    if a == r || (a.is_nan() && r.is_nan()) {
        return 0.0;
    }
    if !a.is_finite() || !r.is_finite() {
        return f64::INFINITY;
    }
    let spacing = if r.abs() < f64::MIN_POSITIVE {
        f64::from_bits(1)
    } else {
        // 2^(e - 52), e >= -1022 (2^(e - 52) by one powi would overflow 1 / 2^-(e - 52)).
        let e = r.abs().log2().floor() as i32;
        2f64.powi(e) * 2f64.powi(-52)
    };
    (a - r).abs() / spacing
}

/// `n` log-uniform magnitudes in `[lo, hi]` with random signs (or all positive).
fn log_uniform(rng: &mut ChaCha8Rng, n: usize, lo: f64, hi: f64, signed: bool) -> Vec<f64> {
    (0..n)
        .map(|_| {
            let v = (rng.random_range(lo.ln()..hi.ln())).exp();
            if signed && rng.random_bool(0.5) {
                -v
            } else {
                v
            }
        })
        .collect()
}

fn uniform(rng: &mut ChaCha8Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// The special values every function is tried on.
fn specials() -> Vec<f64> {
    vec![
        0.0,
        -0.0,
        1.0,
        -1.0,
        0.5,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NAN,
        f64::MAX,
        -f64::MAX,
        f64::MIN_POSITIVE,
        1e-310,
        -1e-310,
        f64::EPSILON,
    ]
}

struct Case {
    name: &'static str,
    call: &'static str,
    reference: fn(f64, f64) -> f64,
    /// Bound on the ulp error against libm over the random inputs.
    bound: f64,
    inputs: Vec<(f64, f64)>,
}

fn unary(xs: Vec<f64>) -> Vec<(f64, f64)> {
    xs.into_iter().chain(specials()).map(|x| (x, 0.0)).collect()
}

fn cases() -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let r = &mut rng;
    const N: usize = 20_000;
    let pi2 = std::f64::consts::FRAC_PI_2;
    // Arguments a few ulp from multiples of pi/2, where the reduction cancels.
    let mut near_pio2: Vec<f64> = (1..2000)
        .map(|k| {
            let m = k as f64 * pi2;
            f64::from_bits(m.to_bits() + (k % 7) as u64) - 0.0
        })
        .collect();
    near_pio2.extend((1..2000).map(|k| -(k as f64 * 3.0 * pi2)));
    let trig = |r: &mut ChaCha8Rng| {
        let mut v = uniform(r, N, -10.0, 10.0);
        v.extend(log_uniform(r, N, 1e-12, 1e6, true));
        // Payne–Hanek's range, to the largest doubles.
        v.extend(log_uniform(r, N / 2, 1e6, 1.7e308, true));
        v.extend(near_pio2.iter().copied());
        v
    };
    let logs = |r: &mut ChaCha8Rng| {
        let mut v = log_uniform(r, N, 1e-300, 1e300, false);
        v.extend(uniform(r, N, 0.5, 2.0));
        v.extend(uniform(r, N / 4, 1.0 - 1e-6, 1.0 + 1e-6));
        v.extend((-60..60).map(|k| 2f64.powi(k)));
        v.extend((-20..20).map(|k| 10f64.powi(k)));
        v.extend([1e-320, 5e-324, -3.0]);
        v
    };
    // |y ln x| <= 9: where system files use pow.
    let pows_moderate = |r: &mut ChaCha8Rng| {
        let mut v: Vec<(f64, f64)> = (0..N)
            .map(|_| {
                (
                    (r.random_range(-3.0..3.0f64)).exp(),
                    r.random_range(-3.0..3.0),
                )
            })
            .collect();
        v.extend((0..N / 4).map(|_| (r.random_range(0.5..2.0), r.random_range(-12.0..12.0))));
        v
    };
    let pows = |r: &mut ChaCha8Rng| {
        let mut v: Vec<(f64, f64)> = (0..N)
            .map(|_| {
                (
                    (r.random_range(-12.0..12.0f64)).exp(),
                    r.random_range(-40.0..40.0),
                )
            })
            .collect();
        v.extend((0..N / 4).map(|_| (r.random_range(-3.0..3.0), r.random_range(-30..30) as f64)));
        v.extend((0..N / 4).map(|_| (r.random_range(0.9..1.1), r.random_range(-5000.0..5000.0))));
        let s = specials();
        for &x in &s {
            for &y in &s {
                v.push((x, y));
            }
        }
        v.extend([
            (-8.0, 1.0 / 3.0),
            (2.0, 1024.0),
            (2.0, -1074.0),
            (2.0, 0.5),
            (-2.0, 3.0),
        ]);
        v
    };
    let atan2s = |r: &mut ChaCha8Rng| {
        let ys = log_uniform(r, N, 1e-200, 1e200, true);
        let xs = log_uniform(r, N, 1e-200, 1e200, true);
        let mut v: Vec<(f64, f64)> = ys.into_iter().zip(xs).collect();
        let s = specials();
        for &x in &s {
            for &y in &s {
                v.push((y, x));
            }
        }
        v
    };
    vec![
        Case {
            name: "sin",
            call: "m_sin(x)",
            reference: |x, _| x.sin(),
            bound: 1.0,
            inputs: unary(trig(r)),
        },
        Case {
            name: "cos",
            call: "m_cos(x)",
            reference: |x, _| x.cos(),
            bound: 1.0,
            inputs: unary(trig(r)),
        },
        Case {
            name: "tan",
            call: "m_tan(x)",
            reference: |x, _| x.tan(),
            bound: 1.0,
            inputs: unary(trig(r)),
        },
        Case {
            name: "exp",
            call: "m_exp(x)",
            reference: |x, _| x.exp(),
            bound: 1.0,
            inputs: unary({
                let mut v = uniform(r, N, -745.2, 709.8);
                v.extend(uniform(r, N, -2.0, 2.0));
                v.extend(log_uniform(r, N / 4, 1e-20, 1e-5, true));
                v
            }),
        },
        Case {
            name: "log",
            call: "m_log(x)",
            reference: |x, _| x.ln(),
            bound: 1.0,
            inputs: unary(logs(r)),
        },
        Case {
            name: "log2",
            call: "m_log2(x)",
            reference: |x, _| x.log2(),
            bound: 1.0,
            inputs: unary(logs(r)),
        },
        Case {
            name: "log10",
            call: "m_log10(x)",
            reference: |x, _| x.log10(),
            // glibc's log10 is itself up to 2 ulp off (its manual's table of libm errors);
            // at the worst point here, 1.7258573788588714, ours is the correctly rounded
            // value and glibc's is 2 ulp below it.
            bound: 2.0,
            inputs: unary(logs(r)),
        },
        Case {
            name: "pow",
            call: "m_pow(x, y)",
            reference: |x, y| x.powf(y),
            bound: 1.0,
            inputs: pows_moderate(r),
        },
        // Out to over- and underflow (|y ln x| up to ~745): exp(y ln x) magnifies the error
        // of ln's pair (fdlibm's log polynomial: ~2^-59.5 relative, against the 2^-63.5
        // that the last bit at |y ln x| = 745 needs) by |y ln x|. glibc's pow is correctly
        // rounded, so the bound is ours.
        Case {
            name: "pow wide",
            call: "m_pow(x, y)",
            reference: |x, y| x.powf(y),
            bound: 4.0,
            inputs: pows(r),
        },
        Case {
            name: "atan",
            call: "m_atan(x)",
            reference: |x, _| x.atan(),
            bound: 1.0,
            inputs: unary({
                let mut v = uniform(r, N, -3.0, 3.0);
                v.extend(log_uniform(r, N, 1e-20, 1e25, true));
                v
            }),
        },
        Case {
            name: "asin",
            call: "m_asin(x)",
            reference: |x, _| x.asin(),
            bound: 1.0,
            inputs: unary({
                let mut v = uniform(r, N, -1.0, 1.0);
                v.extend(uniform(r, N / 4, 0.97, 1.0));
                v.extend(log_uniform(r, N / 4, 1e-20, 1e-3, true));
                v.extend([1.5, -2.0]);
                v
            }),
        },
        Case {
            name: "acos",
            call: "m_acos(x)",
            reference: |x, _| x.acos(),
            bound: 1.0,
            inputs: unary({
                let mut v = uniform(r, N, -1.0, 1.0);
                v.extend(uniform(r, N / 4, 0.97, 1.0));
                v.extend(uniform(r, N / 4, -1.0, -0.97));
                v.extend([1.5, -2.0]);
                v
            }),
        },
        Case {
            name: "atan2",
            call: "m_atan2(x, y)",
            reference: |y, x| y.atan2(x),
            bound: 1.0,
            inputs: atan2s(r),
        },
        Case {
            name: "sinh",
            call: "m_sinh(x)",
            reference: |x, _| x.sinh(),
            bound: 2.0,
            inputs: unary({
                let mut v = uniform(r, N, -712.0, 712.0);
                v.extend(uniform(r, N, -3.0, 3.0));
                v.extend(log_uniform(r, N / 4, 1e-20, 1e-3, true));
                v
            }),
        },
        Case {
            name: "cosh",
            call: "m_cosh(x)",
            reference: |x, _| x.cosh(),
            bound: 2.0,
            inputs: unary({
                let mut v = uniform(r, N, -712.0, 712.0);
                v.extend(uniform(r, N, -3.0, 3.0));
                v
            }),
        },
        Case {
            name: "tanh",
            call: "m_tanh(x)",
            reference: |x, _| x.tanh(),
            // fdlibm's tanh, 2 ulp from the exact value at 0.5273727817327263 (checked to 60
            // digits), where glibc is 1 ulp the other side.
            bound: 3.0,
            inputs: unary({
                let mut v = uniform(r, N, -25.0, 25.0);
                v.extend(log_uniform(r, N / 4, 1e-20, 1e-3, true));
                v
            }),
        },
        Case {
            name: "cbrt",
            call: "m_cbrt(x)",
            reference: |x, _| x.cbrt(),
            bound: 1.0,
            inputs: unary(log_uniform(r, N, 1e-300, 1e300, true)),
        },
        Case {
            name: "hypot",
            call: "m_hypot(x, y)",
            reference: |x, y| x.hypot(y),
            bound: 1.0,
            inputs: {
                let xs = log_uniform(r, N, 1e-300, 1e300, true);
                let ys = log_uniform(r, N, 1e-300, 1e300, true);
                let mut v: Vec<(f64, f64)> = xs.into_iter().zip(ys).collect();
                v.extend(
                    uniform(r, N, -10.0, 10.0)
                        .into_iter()
                        .zip(uniform(r, N, -10.0, 10.0)),
                );
                let s = specials();
                for &x in &s {
                    for &y in &s {
                        v.push((x, y));
                    }
                }
                v
            },
        },
        Case {
            name: "radians",
            call: "m_radians(x)",
            reference: |x, _| x.to_radians(),
            bound: 0.0,
            inputs: unary(log_uniform(r, N, 1e-10, 1e10, true)),
        },
        Case {
            name: "degrees",
            call: "m_degrees(x)",
            reference: |x, _| x.to_degrees(),
            bound: 1.0,
            inputs: unary(log_uniform(r, N, 1e-10, 1e10, true)),
        },
    ]
}

/// Every function over its inputs: the largest ulp error against libm within the bound, and
/// the special values (infinities, NaN, signed zeros, overflow, underflow) exactly as
/// libm's, sign of zero included.
#[test]
fn f64_elementary_functions_match_libm() {
    let Some(ctx) = common::gpu() else { return };
    if !ctx.summary().shader_f64 {
        common::skip_message("skipping the f64 functions: the adapter has no SHADER_F64");
        return;
    }
    let mut report = Vec::new();
    let mut failures = Vec::new();
    for case in cases() {
        let got = eval(ctx, case.call, &case.inputs);
        let mut worst = (0.0f64, 0.0, 0.0);
        let mut specials_wrong = Vec::new();
        let mut sum = 0.0;
        for (&(x, y), &g) in case.inputs.iter().zip(&got) {
            let r = (case.reference)(x, y);
            let special = !x.is_finite() || !y.is_finite() || !r.is_finite() || r == 0.0;
            if special {
                let same = (g.is_nan() && r.is_nan())
                    || (g == r && g.is_sign_negative() == r.is_sign_negative());
                // Subnormal results are not kept to the last bit (the header says so).
                let tiny = r.abs() < f64::MIN_POSITIVE && g.abs() < f64::MIN_POSITIVE;
                if !same && !tiny {
                    specials_wrong.push((x, y, g, r));
                }
                continue;
            }
            if r.abs() < f64::MIN_POSITIVE {
                continue;
            }
            let u = ulps(g, r);
            sum += u;
            if u > worst.0 {
                worst = (u, x, y);
            }
        }
        let mean = sum / case.inputs.len() as f64;
        report.push(format!(
            "{:8} max {:.3} ulp at ({:e}, {:e}), mean {mean:.3}, {} inputs",
            case.name,
            worst.0,
            worst.1,
            worst.2,
            case.inputs.len()
        ));
        if !specials_wrong.is_empty() {
            failures.push(format!(
                "{}: special values differ from libm (x, y, gpu, libm): {:?}",
                case.name,
                &specials_wrong[..specials_wrong.len().min(8)]
            ));
        }
        if worst.0 > case.bound {
            failures.push(format!(
                "{}: {} ulp at ({:e}, {:e}) > {}",
                case.name, worst.0, worst.1, worst.2, case.bound
            ));
        }
    }
    eprintln!(
        "f64 elementary functions against libm on {}:",
        ctx.summary().name
    );
    for line in report {
        eprintln!("  {line}");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
