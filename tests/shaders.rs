//! Every composed WGSL source parses and validates with naga (no GPU needed), and the
//! host's uniform structs have the size WGSL gives them.

use bkde::gpu::shader;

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
    for (name, src) in &sources {
        // Only the native-f64 Gram needs FLOAT64; everything else must validate without it
        // (GL, WebGPU and Metal adapters have no f64).
        let caps = if name.ends_with("/f64") {
            naga::valid::Capabilities::FLOAT64
        } else {
            naga::valid::Capabilities::empty()
        };
        validate(name, src, caps);
    }
}

#[test]
fn the_f64_gram_needs_float64_and_the_emulated_one_does_not() {
    let f64_src = shader::gram_source(true, None);
    let module = parse("gram/f64", &f64_src);
    let no_f64 = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module);
    assert!(no_f64.is_err(), "the f64 accumulator must require FLOAT64");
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

#[test]
fn uniform_structs_match_their_wgsl_layout() {
    let flow = parse(
        "flow",
        &shader::flow_source(include_str!("../shaders/pendulum.wgsl")),
    );
    assert_eq!(
        struct_size(&flow, "FlowParams") as usize,
        std::mem::size_of::<bkde::gpu::FlowParams>()
    );
    assert_eq!(
        struct_size(&flow, "SysParams") as usize,
        std::mem::size_of::<bkde::gpu::SysParams>()
    );
    let sample = parse(
        "sample",
        &shader::sample_source(include_str!("../shaders/cable3.wgsl"), 6),
    );
    assert_eq!(
        struct_size(&sample, "SampleParams") as usize,
        std::mem::size_of::<bkde::gpu::SampleParams>()
    );
    let gram = parse(
        "gram",
        &shader::gram_source(
            false,
            Some((
                2,
                bkde::observables::ShaderLiftKind::Rbf(Default::default()),
            )),
        ),
    );
    assert_eq!(
        struct_size(&gram, "GramParams") as usize,
        std::mem::size_of::<bkde::gpu::GramParams>()
    );
}

#[test]
fn the_header_carries_the_rust_constants() {
    let h = shader::header();
    assert!(h.contains(&format!("const WG: u32 = {}u;", shader::WG)));
    assert!(h.contains(&format!("const PER: u32 = {}u;", shader::HALTON_PER)));
    // The tableau's nonzero coefficients as literals, in the order of the loop they replace.
    let step = shader::rk_step_source();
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
    // The first primes as the walk's literal bases.
    let walk = shader::halton_walk(3);
    for (c, b) in [(0, 2), (1, 3), (2, 5)] {
        assert!(
            walk.contains(&format!("n[{c}] = digits_next(w[{c}], {b}u);")),
            "{walk}"
        );
    }
}
