//! Every composed WGSL source parses and validates with naga (no GPU needed), and the
//! host's uniform structs have the size WGSL gives them.

use bkde::backend::gpu::shader;
use bkde::backend::gpu::{Precision, Real};
use bkde::integrate::RkMethod;

fn parse(name: &str, src: &str) -> naga::Module {
    naga::front::wgsl::parse_str(src).unwrap_or_else(|e| {
        panic!("{name}: {}", e.emit_to_string(src));
    })
}

fn validate(name: &str, src: &str, caps: naga::valid::Capabilities) -> naga::Module {
    let module = parse(name, src);
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
    module
}

#[test]
fn every_composed_shader_validates() {
    let sources = shader::all_sources();
    assert!(
        sources.len() >= 10,
        "expected all kernels, got {}",
        sources.len()
    );
    for c in &sources {
        // Only the f64 kernels and f64 accumulators need FLOAT64; everything else must
        // validate without it (GL, WebGPU and Metal adapters have no f64).
        let caps = if c.needs_f64 {
            naga::valid::Capabilities::FLOAT64
        } else {
            naga::valid::Capabilities::empty()
        };
        validate(&c.name, &c.source, caps);
    }
    // Every kernel in both scalar types, both methods.
    for name in [
        "flow/cable3/rk8/f64",
        "flow/pendulum/rk4/f32",
        "sample/cable3/f64",
        "sample/pendulum/sobol+shift/f32",
        "points/6d/scrambled-halton/f64",
        "points/2d/halton+shift/f32",
    ] {
        assert!(sources.iter().any(|c| c.name == name), "no {name}");
    }
}

#[test]
fn the_f64_kernels_need_float64_and_the_df64_ones_do_not() {
    let without_f64 = |src: &str| {
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&parse("f64 probe", src))
        .is_ok()
    };
    assert!(!without_f64(&shader::gram_source(
        Precision::F64,
        true,
        None
    )));
    assert!(!without_f64(&shader::gram_source(
        Precision::F32,
        true,
        None
    )));
    assert!(without_f64(&shader::gram_source(
        Precision::Df64,
        true,
        None
    )));
    let pendulum = include_str!("../shaders/pendulum.wgsl");
    assert!(!without_f64(&shader::flow_source(
        pendulum,
        RkMethod::Rk4,
        Real::F64
    )));
    assert!(without_f64(&shader::flow_source(
        pendulum,
        RkMethod::Rk4,
        Real::F32
    )));
}

fn struct_size(module: &naga::Module, name: &str) -> u32 {
    module
        .types
        .iter()
        .find_map(|(_, ty)| match (&ty.name, &ty.inner) {
            (Some(n), naga::TypeInner::Struct { span, .. }) if n == name => Some(*span),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no struct {name}"))
}

/// The byte offset of member `member` of struct `name`.
fn member_offset(module: &naga::Module, name: &str, member: &str) -> u32 {
    module
        .types
        .iter()
        .find_map(|(_, ty)| match (&ty.name, &ty.inner) {
            (Some(n), naga::TypeInner::Struct { members, .. }) if n == name => members
                .iter()
                .find(|m| m.name.as_deref() == Some(member))
                .map(|m| m.offset),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no {name}.{member}"))
}

#[test]
fn uniform_structs_match_their_wgsl_layout() {
    let pendulum = include_str!("../shaders/pendulum.wgsl");
    let host = std::mem::size_of::<bkde::backend::gpu::FlowParams>();
    for real in [Real::F64, Real::F32] {
        let flow = parse("flow", &shader::flow_source(pendulum, RkMethod::Rk4, real));
        // `h`, one `Real`, at byte 32 ([`Real::words`]); the host's struct holds the rest.
        assert_eq!(member_offset(&flow, "FlowParams", "h"), 32);
        assert!(
            struct_size(&flow, "FlowParams") as usize <= host,
            "{real:?}"
        );
    }
    let sample = parse(
        "sample",
        &shader::sample_source(
            include_str!("../shaders/cable3.wgsl"),
            6,
            Real::F64,
            &Default::default(),
            false,
        ),
    );
    assert_eq!(
        struct_size(&sample, "SampleParams") as usize,
        std::mem::size_of::<bkde::backend::gpu::SampleParams>()
    );
    let gram = parse(
        "gram",
        &shader::gram_source(
            Precision::Df64,
            true,
            Some((
                2,
                bkde::observables::ShaderLiftKind::Rbf(Default::default()),
            )),
        ),
    );
    assert_eq!(
        struct_size(&gram, "GramParams") as usize,
        std::mem::size_of::<bkde::backend::gpu::GramParams>()
    );
}

#[test]
fn the_header_carries_the_rust_constants() {
    for (real, ty, tol) in [(Real::F64, "f64", "1e-10"), (Real::F32, "f32", "1e-6")] {
        let h = shader::header(real);
        assert!(h.contains(&format!("alias Real = {ty};")), "{h}");
        assert!(h.contains(&format!("const WG: u32 = {}u;", shader::WG)));
        assert!(h.contains(&format!("const PER: u32 = {}u;", shader::HALTON_PER)));
        assert!(
            h.contains(&format!("const ROOT_TIME_TOL: Real = {tol};")),
            "{h}"
        );
        // The Gram kernels stage the same bytes of rows whatever the precision.
        let (rows, rrows) = shader::rows(real);
        assert_eq!(rows as u64 * real.bytes(), shader::ROWS as u64 * 4);
        assert_eq!(rrows as u64 * real.bytes(), shader::RROWS as u64 * 4);
    }
    // The tableau's nonzero coefficients as literals, in the order of the loop they replace.
    let step = shader::rk_step_source(RkMethod::Rk4, Real::F32);
    assert!(step.contains("let k0 = rhs(x, mode);"), "{step}");
    assert!(step.contains("s1[c] = s1[c] + h * 0.5 * k0[c];"), "{step}");
    assert!(step.contains("s3[c] = s3[c] + h * 1.0 * k2[c];"), "{step}");
    assert!(
        step.contains(
            "out[c] = out[c] + h * 0.16666667 * k0[c] + h * 0.33333334 * k1[c] \
             + h * 0.33333334 * k2[c] + h * 0.16666667 * k3[c];"
        ),
        "{step}"
    );
    // In f64 the coefficients round-trip: the CPU's tableau, RK4 and RK8 alike.
    let step = shader::rk_step_source(RkMethod::Rk4, Real::F64);
    assert!(
        step.contains("+ h * 0.16666666666666666 * k0[c] + h * 0.3333333333333333 * k1[c]"),
        "{step}"
    );
    let rk8 = shader::rk_step_source(RkMethod::Rk8, Real::F64);
    assert!(rk8.contains("let k11 = rhs(s11, mode);"), "{rk8}");
    for &b in bkde::integrate::RK8.b.iter().filter(|&&b| b != 0.0) {
        assert!(rk8.contains(&Real::F64.literal(b)), "{b:?} not in {rk8}");
    }
    // The first primes as the walk's literal bases.
    let walk = shader::halton_walk(3);
    for (c, b) in [(0, 2), (1, 3), (2, 5)] {
        assert!(
            walk.contains(&format!("n[{c}] = digits_next(w[{c}], {b}u);")),
            "{walk}"
        );
    }
}
