//! Systems written as files: the built-ins as files give the built-ins' samples and flow
//! maps, every shipped file's generated WGSL validates and runs like its CPU flow on
//! whatever adapter is present, and bad files are errors that name the line and column.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, FileSystem, Pendulum, PendulumParams, System};
use bkde::{Compute, Cpu, Integrator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn systems_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("systems")
}

fn load(name: &str) -> FileSystem {
    FileSystem::load(&systems_dir().join(name), Default::default())
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Every shipped system file.
fn shipped() -> Vec<(String, FileSystem)> {
    let mut out: Vec<_> = std::fs::read_dir(systems_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let sys = load(&name);
            (name, sys)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(out.len() >= 6, "expected the built-ins and the examples");
    out
}

#[test]
fn the_pendulum_file_samples_table_1s_set() {
    let file = load("pendulum.toml");
    let builtin = Pendulum::new(PendulumParams::default()).unwrap();
    let a = sample(&Cpu, &file, SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    let b = sample(&Cpu, &builtin, SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    assert_eq!(a.len(), 51_558);
    assert_eq!(a.indices, b.indices);
    assert_eq!(a.states, b.states);
    assert_eq!(file.bounds(), builtin.bounds());
    assert_eq!(file.h_max(), builtin.h_max());
}

#[test]
fn the_cable3_file_samples_table_2s_set() {
    let file = load("cable3.toml");
    let builtin = Cable3::new(Cable3Params::default()).unwrap();
    let a = sample(&Cpu, &file, SampleRequest::Accepted(36_074), 0, &|_| {}).unwrap();
    let b = sample(&Cpu, &builtin, SampleRequest::Accepted(36_074), 0, &|_| {}).unwrap();
    assert_eq!(a.len(), 36_074);
    assert_eq!(a.indices, b.indices);
    assert_eq!(a.states, b.states);
    assert_eq!(file.equilibrium(), builtin.equilibrium());
}

/// Largest `|a - b| / max(|b|, 1)` (relative, and absolute near zero).
fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// Largest `|a - b|` of a batch of states, relative to each coordinate's box width.
fn box_error(a: &[f64], b: &[f64], sys: &dyn System) -> f64 {
    let d = sys.dim();
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(k, (p, q))| (p - q).abs() / sys.bounds()[k % d].width())
        .fold(0.0, f64::max)
}

/// 10^4 random states of the box (and of the region), with and without random inputs.
fn random_states(sys: &dyn System, n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = bkde::data::random_region_states(sys, n / 2, seed).unwrap();
    for _ in 0..n - n / 2 {
        for b in sys.bounds() {
            x.push(rng.random_range(b.lo..=b.hi));
        }
    }
    let mut u = Vec::new();
    for _ in 0..n {
        for b in sys.input_bounds() {
            u.push(rng.random_range(b.lo..=b.hi));
        }
    }
    (x, u)
}

/// The CPU f64 flow maps of a file and of its built-in agree to 1e-13 relative (the file
/// is written in the built-in's order of operations, so they agree bit for bit here; the
/// tolerance leaves room for a libm whose `sin` rounds differently in one of them),
/// autonomous and forced.
fn same_flow(file: &dyn System, builtin: &dyn System) -> usize {
    let (x, u) = random_states(builtin, 10_000, 5);
    let integ = Integrator::for_system(builtin);
    assert_eq!(Integrator::for_system(file), integ);
    let a = Cpu.flow_map(file, &integ, &x).unwrap();
    let b = Cpu.flow_map(builtin, &integ, &x).unwrap();
    let err = max_rel(&a, &b);
    eprintln!("{}: flow map max relative difference {err:e}", file.name());
    assert!(err <= 1e-13, "{}: {err:e}", file.name());
    let a = Cpu.forced_flow_map(file, &integ, &x, &u).unwrap();
    let b = Cpu.forced_flow_map(builtin, &integ, &x, &u).unwrap();
    let err = max_rel(&a, &b);
    eprintln!(
        "{}: forced flow map max relative difference {err:e}",
        file.name()
    );
    assert!(err <= 1e-13, "{}: {err:e}", file.name());
    // How many of the states change mode within the step (switch crossings).
    let d = builtin.dim();
    let mut scratch = vec![0.0; builtin.n_switches()];
    x.chunks(d)
        .zip(b.chunks(d))
        .filter(|(x0, x1)| builtin.mode(x0, &mut scratch) != builtin.mode(x1, &mut scratch))
        .count()
}

#[test]
fn the_pendulum_file_flows_like_the_built_in() {
    let file = load("pendulum.toml");
    same_flow(&file, &Pendulum::new(PendulumParams::default()).unwrap());
}

#[test]
fn the_cable3_file_flows_like_the_built_in_across_switches() {
    let file = load("cable3.toml");
    let crossings = same_flow(&file, &Cable3::new(Cable3Params::default()).unwrap());
    eprintln!("cable3: {crossings} of 10000 states cross a switch in the step");
    assert!(crossings > 100, "{crossings}");
}

#[test]
fn overrides_reach_a_files_parameters() {
    let opts = bkde::SystemOptions {
        dt: Some(0.05),
        damping: Some(0.0),
        u_max: Some(2.0),
    };
    let file = FileSystem::load(&systems_dir().join("pendulum.toml"), opts).unwrap();
    let builtin = bkde::SystemKind::Pendulum.build(opts).unwrap();
    assert_eq!(file.dt(), 0.05);
    assert_eq!(file.input_bounds(), builtin.input_bounds());
    same_flow(&file, builtin.as_ref());
    // A file without a `damping` parameter refuses the override.
    let err = FileSystem::load(
        &systems_dir().join("vanderpol.toml"),
        bkde::SystemOptions {
            damping: Some(0.1),
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("no parameter named `damping`"), "{err}");
}

/// Parses and validates `src`, with FLOAT64 when its name says it is an f64 kernel (the
/// f32 ones must validate without it).
fn validate(name: &str, src: &str) {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
    let caps = if name.ends_with("F64") {
        naga::valid::Capabilities::FLOAT64
    } else {
        naga::valid::Capabilities::empty()
    };
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
}

#[test]
fn every_shipped_files_generated_wgsl_validates() {
    for (name, sys) in shipped() {
        let w = sys
            .wgsl()
            .unwrap_or_else(|| panic!("{name}: no WGSL: {:?}", sys.wgsl_source()));
        use bkde::backend::gpu::Real;
        for real in [Real::F64, Real::F32] {
            validate(
                &format!("flow/{name}/{real:?}"),
                &bkde::backend::gpu::shader::flow_source(
                    &w.source,
                    bkde::integrate::RkMethod::Rk4,
                    real,
                ),
            );
            validate(
                &format!("sample/{name}/{real:?}"),
                &bkde::backend::gpu::shader::sample_source(
                    &w.source,
                    sys.dim(),
                    real,
                    &Default::default(),
                    false,
                ),
            );
        }
        // The file's names never reach WGSL: only indices do (`x` is the kernels' own
        // name of the state array).
        for s in sys.state_names().iter().filter(|s| **s != "x") {
            assert!(
                !w.source
                    .lines()
                    .filter(|l| !l.trim_start().starts_with("//"))
                    .any(|l| l
                        .split(|c: char| !c.is_alphanumeric() && c != '_')
                        .any(|t| t == *s)),
                "{name}: state `{s}` appears in the generated code"
            );
        }
    }
}

/// One step of every shipped file on the GPU (f32) against the CPU (f64), relative to each
/// coordinate's box width, at the built-ins' tolerance (1e-4: f32 RK with switch location);
/// and the sampled sets, which the host decides in f64 near the energy bound, equal.
#[test]
fn every_shipped_file_runs_on_the_gpu_like_the_cpu() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    for (name, sys) in shipped() {
        let x = bkde::data::random_region_states(&sys, 2048, 3).unwrap();
        let integ = Integrator::for_system(&sys);
        let g = gpu.flow_map(&sys, &integ, &x).unwrap();
        let c = Cpu.flow_map(&sys, &integ, &x).unwrap();
        let d = sys.dim();
        let worst = box_error(&g, &c, &sys);
        eprintln!("{name}: GPU one-step relative error {worst:e}");
        assert!(worst < 1e-4, "{name}: {worst:e}");
        let a = sample(&gpu, &sys, SampleRequest::Raw(50_000), 0, &|_| {}).unwrap();
        let b = sample(&Cpu, &sys, SampleRequest::Raw(50_000), 0, &|_| {}).unwrap();
        assert_eq!(a.indices, b.indices, "{name}");
        if sys.input_dim() > 0 {
            let u = vec![0.5 * sys.input_bounds()[0].hi; x.len() / d * sys.input_dim()];
            let g = gpu.forced_flow_map(&sys, &integ, &x, &u).unwrap();
            let c = Cpu.forced_flow_map(&sys, &integ, &x, &u).unwrap();
            let worst = box_error(&g, &c, &sys);
            assert!(worst < 1e-4, "{name} forced: {worst:e}");
        }
    }
}

/// The generated pendulum and cable3 kernels against the hand-written ones, on the GPU.
#[test]
fn generated_kernels_match_the_hand_written_ones() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let pairs: [(FileSystem, Box<dyn System>, f64); 2] = [
        (
            load("pendulum.toml"),
            Box::new(Pendulum::new(PendulumParams::default()).unwrap()),
            1e-5,
        ),
        (
            load("cable3.toml"),
            Box::new(Cable3::new(Cable3Params::default()).unwrap()),
            1e-4,
        ),
    ];
    for (file, builtin, tol) in &pairs {
        let x = bkde::data::random_region_states(builtin.as_ref(), 4096, 11).unwrap();
        let integ = Integrator::for_system(builtin.as_ref());
        let a = gpu.flow_map(file, &integ, &x).unwrap();
        let b = gpu.flow_map(builtin.as_ref(), &integ, &x).unwrap();
        let worst = box_error(&a, &b, builtin.as_ref());
        eprintln!(
            "{}: generated vs hand-written kernel {worst:e}",
            file.name()
        );
        assert!(worst < *tol, "{}: {worst:e}", file.name());
    }
}

/// A file's text with one key's value replaced (`key = value` lines), loaded; the error's
/// message.
fn error_of(text: &str) -> String {
    FileSystem::parse(Path::new("bad.toml"), text, Default::default())
        .map(|_| "loaded".to_string())
        .unwrap_or_else(|e| e.to_string())
}

const GOOD: &str = r#"states = ["x", "v"]
inputs = ["u"]
dt = 0.1
energy = "0.5 * v^2 + 0.5 * k * x^2"
h_max = 1

[parameters]
k = 2
zero = 0

[define]
spring = "-k * x"

[rhs]
x = "v"
v = "spring + u"

[box]
x = [-1, 1]
v = [-1.5, 1.5]

[input_box]
u = [-1, 1]
"#;

/// `GOOD` with `from` replaced by `to`.
fn with(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "{from}");
    GOOD.replacen(from, to, 1)
}

/// The error names `bad.toml:line:column` and says `what`.
fn assert_error(text: &str, place: &str, what: &str) {
    let e = error_of(text);
    // A place that ends in `:` is a line alone.
    let prefix = if place.ends_with(':') {
        format!("bad.toml:{place}")
    } else {
        format!("bad.toml:{place}: ")
    };
    assert!(
        e.starts_with(&prefix),
        "expected bad.toml:{place}, got: {e}"
    );
    assert!(e.contains(what), "expected `{what}` in: {e}");
}

#[test]
fn the_good_file_loads_and_is_what_it_says() {
    let sys = FileSystem::parse(Path::new("good.toml"), GOOD, Default::default()).unwrap();
    let mut dx = [0.0; 2];
    sys.rhs_forced(&[0.5, -0.25], &[0.125], 0, &mut dx);
    assert_eq!(dx, [-0.25, -2.0 * 0.5 + 0.125]);
    assert_eq!(sys.energy(&[0.5, 1.0]), 0.5 + 0.25);
    assert_eq!(sys.default_substeps(), 20);
}

#[test]
fn bad_files_name_the_line_and_column() {
    // Syntax: the column of the fault inside the expression.
    assert_error(
        &with(r#"v = "spring + u""#, r#"v = "spring + * u""#),
        "16:15",
        "expected",
    );
    assert_error(&with("dt = 0.1", "dt = [0.1"), "4:1", "expected");
    // Unknown names, an input used but not declared.
    assert_error(
        &with(r#"v = "spring + u""#, r#"v = "spring + w""#),
        "16:15",
        "unknown name `w`",
    );
    assert_error(
        &with(r#"inputs = ["u"]"#, "").replace("[input_box]\nu = [-1, 1]\n", ""),
        "16:15",
        "unknown name `u`",
    );
    // A cycle between intermediates.
    assert_error(
        &with(
            r#"spring = "-k * x""#,
            "spring = \"-k * x + again\"\nagain = \"spring\"",
        ),
        "12:11",
        "defined in terms of itself",
    );
    // A switch must be an intermediate; an equilibrium lies in the box; a box's width is a
    // double.
    assert_error(
        &with("h_max = 1\n", "h_max = 1\nswitches = [\"k\"]\n"),
        "6:13",
        "switch `k` is a parameter",
    );
    assert_error(
        &with("h_max = 1\n", "h_max = 1\nequilibrium = [5, 0]\n"),
        "6:16",
        "equilibrium[0]: x = 5 is outside the box [-1, 1]",
    );
    assert_error(
        &with("x = [-1, 1]", "x = [-1e308, 1e308]"),
        "19:5",
        "box.x: [-1e308, 1e308] is wider than a double holds",
    );
    // Names that would make CSV headers ambiguous.
    assert_error(
        &with(r#"states = ["x", "v"]"#, r#"states = ["x", "step"]"#),
        "1:16",
        "`step` is a column of trajectory files (traj,step,<states>): rename it",
    );
    assert_error(
        &with(r#"inputs = ["u"]"#, r#"inputs = ["x_next"]"#),
        "2:11",
        "`x_next` is a pairs file's column of state `x`'s successor: rename it",
    );
    // Names like functions or WGSL keywords.
    assert_error(
        &with(r#"states = ["x", "v"]"#, r#"states = ["x", "sin"]"#),
        "1:16",
        "named like a function",
    );
    assert_error(&with("k = 2", "let = 2"), "8:1", "reserved word");
    assert_error(
        &with(r#"states = ["x", "v"]"#, r#"states = ["x", "v", "x"]"#),
        "1:21",
        "defined twice",
    );
    // The wrong number of right-hand sides; one for a name that is not a state.
    assert_error(
        &with("x = \"v\"\n", ""),
        "14:1",
        "1 right-hand sides for 2 states: none for `x`",
    );
    assert_error(
        &with("x = \"v\"\n", "x = \"v\"\ny = \"v\"\n"),
        "16:1",
        "not a state",
    );
    // Empty and inverted boxes.
    assert_error(
        &with("x = [-1, 1]", "x = [1, 1]"),
        "19:5",
        "empty or inverted",
    );
    assert_error(
        &with("x = [-1, 1]", "x = [1, -1]"),
        "19:5",
        "empty or inverted",
    );
    // An input box past ±1e12.
    assert_error(
        &with("u = [-1, 1]", "u = [-1e300, 1e300]"),
        "23:5",
        "reaches past",
    );
    assert_error(
        &with("x = [-1, 1]", "x = [-1]"),
        "19:5",
        "expected [lo, hi]",
    );
    // A non-finite H_max; a division by a parameter that is zero.
    assert_error(&with("h_max = 1", "h_max = inf"), "5:9", "not finite");
    assert_error(
        &with("h_max = 1", r#"h_max = "exp(1000)""#),
        "5:10",
        "not finite",
    );
    assert_error(
        &with(r#"spring = "-k * x""#, r#"spring = "-k * x / zero""#),
        "12:20",
        "division by zero: `zero` is 0",
    );
    // An expression that is not finite at a sampled state names the expression and state.
    assert_error(
        &with(r#"v = "spring + u""#, r#"v = "spring + log(x)""#),
        "16:5",
        "at the sampled state (x = ",
    );
    // Parameters are constants; the energy may not read the mode; dt must be positive.
    assert_error(
        &with("k = 2", r#"k = "x""#),
        "8:6",
        "parameters are constants",
    );
    assert_error(
        &with("dt = 0.1", "dt = -0.1"),
        "3:6",
        "not a finite number > 0",
    );
    assert_error(&with("h_max = 1\n", ""), "4:10", "without `h_max`");
    assert_error(
        &with("dt = 0.1", "dt = 0.1\nunknown_key = 1"),
        "4:1",
        "unknown field",
    );
}

#[test]
fn a_bad_file_on_the_command_line_names_the_place_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, with(r#"v = "spring + u""#, r#"v = "spring + w""#)).unwrap();
    let out = dir.path().join("run");
    let o = Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(["edmd", "--system"])
        .arg(&file)
        .arg("--output-dir")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.toml:16:15: rhs.v: unknown name `w`"),
        "{err}"
    );
    assert!(!out.exists(), "a failed run left {}", out.display());
    // A good file runs `edmd` end to end into a run directory that names it.
    let o = Command::new(env!("CARGO_BIN_EXE_bkde"))
        .args(["edmd", "--system"])
        .arg(systems_dir().join("duffing.toml"))
        .args([
            "--accepted",
            "2000",
            "--rbf",
            "30",
            "--n-val",
            "10",
            "--steps",
            "20",
        ])
        .arg("--output-dir")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let metrics = std::fs::read_to_string(out.join("metrics.json")).unwrap();
    assert!(metrics.contains("duffing.toml"), "{metrics}");
}

/// A system file's right-hand side is stepped [`bkde::system::LANES`] states at a time in
/// lockstep; every integration path then equals the one-state-at-a-time integrator
/// ([`Integrator::advance`]) bit for bit: flow maps and trajectories, autonomous and under
/// inputs, RK4 and RK8, switch location on and off, and a batch that is not a whole number
/// of lane groups.
#[test]
fn lockstep_lanes_integrate_every_file_exactly_as_one_state_at_a_time() {
    use bkde::integrate::{RkMethod, Workspace};
    use bkde::system::Forced;
    for (name, sys) in shipped() {
        assert!(sys.prefers_lanes());
        let (d, p) = (sys.dim(), sys.input_dim());
        let (x, u) = random_states(&sys, 203, 11);
        let steps = 3;
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let sequences: Vec<f64> = (0..203 * steps)
            .flat_map(|_| {
                sys.input_bounds()
                    .iter()
                    .map(|b| rng.random_range(b.lo..=b.hi))
                    .collect::<Vec<_>>()
            })
            .collect();
        let base = Integrator::new(4).unwrap();
        for integ in [
            base,
            base.with_method(RkMethod::Rk8),
            base.with_switch_location(false),
        ] {
            let mut ws = Workspace::new(&sys);
            let one = |x0: &[f64], input: Option<&[f64]>, ws: &mut Workspace| {
                let mut y = x0.to_vec();
                match input {
                    None => integ.advance(&sys, &mut y, sys.dt(), ws),
                    Some(u) => integ.advance(&Forced::new(&sys, u).unwrap(), &mut y, sys.dt(), ws),
                }
                y
            };
            let what = format!("{name}, {integ:?}");
            let flow = integ.flow_map(&sys, &x).unwrap();
            let traj = integ.trajectories(&sys, &x, steps).unwrap();
            for (k, x0) in x.chunks(d).enumerate() {
                let mut y = x0.to_vec();
                for t in 0..steps {
                    y = one(&y, None, &mut ws);
                    if t == 0 {
                        assert_eq!(&flow[k * d..(k + 1) * d], &y[..], "{what}: state {k}");
                    }
                    assert_eq!(traj.state(k, t + 1), &y[..], "{what}: state {k}, step {t}");
                }
            }
            if p == 0 {
                continue;
            }
            let forced = integ.forced_flow_map(&sys, &x, &u).unwrap();
            let under = integ
                .forced_trajectories(&sys, &x, &sequences, steps)
                .unwrap();
            for (k, x0) in x.chunks(d).enumerate() {
                let y = one(x0, Some(&u[k * p..(k + 1) * p]), &mut ws);
                assert_eq!(&forced[k * d..(k + 1) * d], &y[..], "{what}: forced {k}");
                let mut y = x0.to_vec();
                for t in 0..steps {
                    let at = (k * steps + t) * p;
                    y = one(&y, Some(&sequences[at..at + p]), &mut ws);
                    assert_eq!(
                        under.state(k, t + 1),
                        &y[..],
                        "{what}: sequence {k}, step {t}"
                    );
                }
            }
        }
    }
}

/// A one-state file (`x` in [-1, 1], no energy) with right-hand side `rhs` and the
/// `[define]` lines `define`.
fn one_state(rhs: &str, define: &str) -> String {
    format!("states = [\"x\"]\ndt = 0.01\n\n[define]\n{define}\n[rhs]\nx = \"{rhs}\"\n\n[box]\nx = [-1, 1]\n")
}

fn parse_text(text: &str) -> bkde::Result<FileSystem> {
    FileSystem::parse(Path::new("bad.toml"), text, Default::default())
}

/// The file's rhs at x = 0.5.
fn rhs_at_half(sys: &FileSystem) -> f64 {
    let mut dx = [0.0];
    sys.rhs_forced(&[0.5], &[], 0, &mut dx);
    dx[0]
}

fn repeat(s: &str, n: usize) -> String {
    s.repeat(n)
}

/// The first 200 characters of a message (some quote a long expression).
fn head(s: impl ToString) -> String {
    s.to_string().chars().take(200).collect()
}

/// Expressions deeper than `expr::MAX_DEPTH` (1000) are refused at their place, naming the
/// limit, where they used to overflow the stack of a later pass (rc 134, or SIGSEGV in
/// Python). This test runs on a harness thread of 2 MiB, a quarter of a main thread's.
#[test]
fn expressions_deeper_than_the_limit_are_errors_at_their_place() {
    let depth = bkde::system::file::MAX_DEPTH;
    assert_eq!(depth, 1000);
    let nest = "parentheses and calls nest more than 1000 deep here (the limit)";
    let ops = "the expression nests more than 1000 operations deep here (the limit)";
    let cases = [
        // The shapes of the probe that overflowed.
        (
            "a flat sum of 30,000 terms",
            format!("x{}", repeat(" + x", 29_999)),
            ops,
        ),
        (
            "10,000 nested parentheses",
            format!("{}x{}", repeat("(", 10_000), repeat(")", 10_000)),
            nest,
        ),
        (
            "10,000 nested calls",
            format!("{}x{}", repeat("sin(", 10_000), repeat(")", 10_000)),
            nest,
        ),
        (
            "100,000 unary minuses",
            format!("{}x", repeat("-", 100_000)),
            ops,
        ),
        (
            "x^x^... 10,000 high",
            format!("x{}", repeat("^x", 10_000)),
            ops,
        ),
        // One past each limit.
        (
            "a sum of 1001 terms",
            format!("x{}", repeat(" + x", depth)),
            ops,
        ),
        (
            "1001 nested parentheses",
            format!("{}x{}", repeat("(", depth + 1), repeat(")", depth + 1)),
            nest,
        ),
        (
            "1000 unary minuses",
            format!("{}x", repeat("-", depth)),
            ops,
        ),
    ];
    for (what, rhs, message) in cases {
        let e = parse_text(&one_state(&rhs, ""))
            .map(|_| ())
            .unwrap_err()
            .to_string();
        // `[rhs]` is line 7; the column is where the limit is crossed.
        assert!(e.starts_with("bad.toml:7:"), "{what}: {}", head(&e));
        assert!(e.contains("rhs.x: "), "{what}: {e}");
        assert!(e.contains(message), "{what}: {e}");
    }
}

/// At the limits every pass runs, on the CPU and into WGSL that naga takes (its parser
/// refuses expressions nested about 200 deep, so the piece binds deep subtrees to `let`s),
/// and the GPU flows like the CPU where an adapter is present.
#[test]
fn expressions_at_the_limit_load_compute_and_build_for_the_gpu() {
    let depth = bkde::system::file::MAX_DEPTH;
    let cases = [
        // (rhs, its value at x = 0.5)
        (format!("x{}", repeat(" + x", depth - 1)), 500.0),
        (
            format!("{}x{}", repeat("(", depth), repeat(")", depth)),
            0.5,
        ),
        (format!("{}x", repeat("-", depth - 1)), -0.5),
        (
            format!("{}x{}", repeat("abs(", depth - 1), repeat(")", depth - 1)),
            0.5,
        ),
        // x^1^1^...: right-associative, 500 high.
        (format!("x{}", repeat("^1", 499)), 0.5),
        // ((x^2)^2)^2... 60 deep: the piece once wrote `a` twice per level (2^60 bytes).
        (format!("{}x{}", repeat("(", 60), repeat("^2)", 60)), 0.0),
    ];
    let gpu = common::gpu_at(bkde::backend::gpu::GpuPrecision::F64)
        .map(|c| bkde::backend::gpu::Gpu::new(c.clone()));
    for (rhs, value) in cases {
        let what = &rhs[..rhs.len().min(40)];
        let sys =
            parse_text(&one_state(&rhs, "")).unwrap_or_else(|e| panic!("{what}: {}", head(e)));
        assert_eq!(rhs_at_half(&sys), value, "{what}");
        let w = sys.wgsl().unwrap_or_else(|| panic!("{what}: no WGSL"));
        assert!(
            w.source.len() < 200_000,
            "{what}: {} bytes of WGSL",
            w.source.len()
        );
        use bkde::backend::gpu::Real;
        for real in [Real::F64, Real::F32] {
            validate(
                &format!("flow/{what}/{real:?}"),
                &bkde::backend::gpu::shader::flow_source(
                    &w.source,
                    bkde::integrate::RkMethod::Rk4,
                    real,
                ),
            );
        }
        if let Some(gpu) = &gpu {
            let x: Vec<f64> = (0..64).map(|i| -1.0 + i as f64 / 32.0).collect();
            let integ = Integrator::for_system(&sys);
            let g = gpu.flow_map(&sys, &integ, &x).unwrap();
            let c = Cpu.flow_map(&sys, &integ, &x).unwrap();
            // f64 on both; 1e-12 of the box leaves room for a driver that reorders the sum.
            let worst = box_error(&g, &c, &sys);
            assert!(worst < 1e-12, "{what}: GPU against CPU {worst:e}");
        }
    }
}

/// A chain of 10,000 `[define]` intermediates, written in either order, loads, computes,
/// and builds for the GPU: definitions are resolved, ordered and compiled one at a time,
/// not by recursion through the chain (which overflowed the stack). A cycle through the
/// whole chain is still named.
#[test]
fn a_long_chain_of_definitions_loads_in_either_order() {
    let n = 10_000;
    let lines: Vec<String> = (0..n)
        .map(|k| match k {
            0 => "d0 = \"x\"".to_string(),
            k => format!("d{k} = \"d{} + 1\"", k - 1),
        })
        .collect();
    let rhs = format!("d{}", n - 1);
    for (order, define) in [
        ("in order", lines.join("\n")),
        (
            "reversed",
            lines.iter().rev().cloned().collect::<Vec<_>>().join("\n"),
        ),
    ] {
        let sys = parse_text(&one_state(&rhs, &define)).unwrap_or_else(|e| panic!("{order}: {e}"));
        assert_eq!(rhs_at_half(&sys), 0.5 + (n - 1) as f64, "{order}");
        let w = sys.wgsl().unwrap();
        validate(
            &format!("flow/chain {order}/F64"),
            &bkde::backend::gpu::shader::flow_source(
                &w.source,
                bkde::integrate::RkMethod::Rk4,
                bkde::backend::gpu::Real::F64,
            ),
        );
    }
    let mut cyclic = lines.clone();
    cyclic[0] = format!("d0 = \"d{} + x\"", n - 1);
    let e = parse_text(&one_state(&rhs, &cyclic.join("\n")))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("is defined in terms of itself"), "{}", head(&e));
}

/// An expression of more than `expr::MAX_NODES` nodes (here 480,000 in a tree 1,000 deep)
/// and a file over `MAX_FILE_BYTES` are refused before they are built; a system file
/// that never ends (`/dev/zero`) is read only up to the limit.
#[test]
fn oversized_expressions_and_files_are_refused() {
    let group = format!("(x{})", repeat(" + x", 599));
    let rhs = format!("{group}{}", repeat(&format!(" + {group}"), 399));
    let e = parse_text(&one_state(&rhs, ""))
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("bad.toml:7:"), "{}", head(&e));
    assert!(
        e.contains("more than 200000 terms and operations (the limit)"),
        "{e}"
    );

    let limit = bkde::system::file::MAX_FILE_BYTES;
    let padded = format!("{}{}", one_state("x", ""), repeat("#", limit));
    let e = parse_text(&padded).map(|_| ()).unwrap_err().to_string();
    assert_eq!(
        e,
        "bad.toml: larger than 2 MiB, the limit for a system file"
    );
    let e = FileSystem::load(Path::new("/dev/zero"), Default::default())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "/dev/zero: larger than 2 MiB, the limit for a system file"
    );
}

/// The GPU keeps its kernels per system: two files of one name (a file edited and loaded
/// again in one Python session) get their own, where the second used to run the first's.
#[test]
fn two_files_of_one_name_get_their_own_gpu_kernels() {
    let Some(ctx) = common::gpu() else { return };
    let gpu = bkde::backend::gpu::Gpu::new(ctx.clone());
    let x: Vec<f64> = (0..64).map(|i| -1.0 + i as f64 / 32.0).collect();
    for rhs in ["x", "-x", "2 * x"] {
        let sys = parse_text(&one_state(rhs, "")).unwrap();
        let integ = Integrator::for_system(&sys);
        let g = gpu.flow_map(&sys, &integ, &x).unwrap();
        let c = Cpu.flow_map(&sys, &integ, &x).unwrap();
        let worst = box_error(&g, &c, &sys);
        assert!(worst < 1e-6, "rhs {rhs}: GPU against CPU {worst:e}");
        let a = sample(&gpu, &sys, SampleRequest::Raw(1000), 0, &|_| {}).unwrap();
        assert_eq!(a.len(), 1000, "rhs {rhs}");
    }
}
