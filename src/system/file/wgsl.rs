//! The WGSL piece of a system file (the interface of `shaders/system.wgsl`), generated
//! from the same resolved trees the CPU bytecode is compiled from.
//!
//! Generated names cannot collide with WGSL keywords or the kernels' own names: an
//! intermediate is `d_<index>`, a state `x[i]`, an input `input(i)`, and the file's names
//! appear only in comments. Constants (the folded parameters) are f32 literals, so a
//! kernel reads no parameter buffer.

use std::fmt::Write;

use super::expr::BinOp;
use super::program::{Func, Resolved, Scope};

/// Inputs the GPU kernels can hold (`held_input` in `shaders/system.wgsl`).
pub const MAX_GPU_INPUTS: usize = 4;

/// Why a file has no GPU piece.
#[derive(Debug, Clone, PartialEq)]
pub struct NoWgsl(pub String);

/// The roots the piece is generated from, resolved in the file's scope.
pub struct Piece<'a> {
    pub name: &'a str,
    pub states: &'a [String],
    pub inputs: usize,
    /// `None`: the region is the box (the energy is 0).
    pub energy: Option<&'a Resolved>,
    pub switches: &'a [Resolved],
    pub rhs: &'a [Resolved],
}

/// The WGSL source, or why there is none.
pub fn generate(scope: &mut Scope, p: &Piece) -> Result<String, NoWgsl> {
    if p.inputs > MAX_GPU_INPUTS {
        return Err(NoWgsl(format!(
            "{} inputs (the GPU kernels hold at most {MAX_GPU_INPUTS})",
            p.inputs
        )));
    }
    let mut out = String::new();
    let dim = p.states.len();
    writeln!(
        out,
        "// {} (generated from its system file by bkde::system::file)\n// state: {}\n",
        p.name.replace('\n', " "),
        p.states.join(", ")
    )
    .expect("writing to a String");
    out.push_str(&format!(
        "const DIM: u32 = {dim}u;\nconst N_SWITCH: u32 = {}u;\nconst N_INPUT: u32 = {}u;\nalias State = array<f32, DIM>;\n\n",
        p.switches.len(),
        p.inputs
    ));
    out.push_str(
        "fn bk_powi(a: f32, n: i32) -> f32 {\n    var r = 1.0;\n    for (var i = 0; i < abs(n); i++) {\n        r *= a;\n    }\n    if (n < 0) {\n        r = 1.0 / r;\n    }\n    return r;\n}\n\n",
    );

    // energy
    let energy = match p.energy {
        Some(e) => e.clone(),
        None => Resolved::Const(0.0),
    };
    let defs = lets(scope, std::slice::from_ref(&energy), "    ")?;
    out.push_str(&format!(
        "fn energy(x: State) -> f32 {{\n{defs}    return {};\n}}\n\n",
        expr(&energy)?
    ));

    // switch_value
    out.push_str("fn switch_value(x: State, i: u32) -> f32 {\n");
    for (i, s) in p.switches.iter().enumerate() {
        let defs = lets(scope, std::slice::from_ref(s), "        ")?;
        out.push_str(&format!(
            "    if (i == {i}u) {{\n{defs}        return {};\n    }}\n",
            expr(s)?
        ));
    }
    out.push_str("    return 1.0;\n}\n\n");

    // rhs
    let defs = lets(scope, p.rhs, "    ")?;
    let parts = p.rhs.iter().map(expr).collect::<Result<Vec<_>, _>>()?;
    out.push_str(&format!(
        "fn rhs(x: State, mode: u32) -> State {{\n{defs}    return State({});\n}}\n",
        parts.join(", ")
    ));
    Ok(out)
}

/// `let d_i = ...;` for every intermediate the roots read, in dependency order.
fn lets(scope: &mut Scope, roots: &[Resolved], indent: &str) -> Result<String, NoWgsl> {
    let mut s = String::new();
    for i in scope.needed_defs(roots) {
        let r = scope
            .resolved_def(i)
            .expect("needed definitions are resolved")
            .clone();
        let name = &scope.defs()[i].name;
        s.push_str(&format!("{indent}let d_{i} = {}; // {name}\n", expr(&r)?));
    }
    Ok(s)
}

/// An f32 literal, parenthesised when negative.
fn literal(v: f64) -> Result<String, NoWgsl> {
    let f = v as f32;
    if !f.is_finite() {
        return Err(NoWgsl(format!("the constant {v} does not fit in f32")));
    }
    let s = format!("{f:?}");
    Ok(if f.is_sign_negative() {
        format!("({s})")
    } else {
        s
    })
}

fn expr(r: &Resolved) -> Result<String, NoWgsl> {
    Ok(match r {
        Resolved::Const(v) => literal(*v)?,
        Resolved::State(i) => format!("x[{i}u]"),
        Resolved::Input(i) => format!("input({i}u)"),
        Resolved::Define(i) => format!("d_{i}"),
        Resolved::On(i) => format!("select(0.0, 1.0, (mode & {}u) != 0u)", 1u32 << i),
        Resolved::Neg(a) => format!("(-{})", expr(a)?),
        Resolved::Powi(a, n) => match n {
            0 => "1.0".to_string(),
            1 => expr(a)?,
            2 => {
                let a = expr(a)?;
                format!("({a} * {a})")
            }
            n => format!("bk_powi({}, {n})", expr(a)?),
        },
        Resolved::Bin(BinOp::Pow, a, b) => format!("pow({}, {})", expr(a)?, expr(b)?),
        Resolved::Bin(op, a, b) => format!("({} {} {})", expr(a)?, op.symbol(), expr(b)?),
        Resolved::Call(f, args) => {
            let a: Vec<String> = args.iter().map(expr).collect::<Result<_, _>>()?;
            match (f, a.as_slice()) {
                (Func::Log10, [x]) => format!("(log({x}) * 0.4342945)"),
                (Func::Cbrt, [x]) => format!("(sign({x}) * pow(abs({x}), 0.33333334))"),
                (Func::Hypot, [x, y]) => format!("length(vec2<f32>({x}, {y}))"),
                (f, args) => format!("{}({})", f.name(), args.join(", ")),
            }
        }
    })
}
