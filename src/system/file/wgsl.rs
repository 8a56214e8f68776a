//! The WGSL piece of a system file (the interface of `shaders/system.wgsl`), generated
//! from the same resolved trees the CPU bytecode is compiled from.
//!
//! Generated names cannot collide with WGSL keywords or the kernels' own names: an
//! intermediate is `d_<index>`, a state `x[i]`, an input `input(i)`, and the file's names
//! appear only in comments. The piece is written in `Real` (f64 or f32, the kernels'
//! precision) with the elementary functions of `shaders/math_f64.wgsl` (`m_sin`, ...), the
//! same operations in the same order as the CPU's bytecode. Constants (the folded
//! parameters) are abstract-float literals with the f64's shortest round-trip digits, exact
//! in f64 (and rounded to f32 by the f32 kernels), so a kernel reads no parameter buffer.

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
        "const DIM: u32 = {dim}u;\nconst N_SWITCH: u32 = {}u;\nconst N_INPUT: u32 = {}u;\nalias State = array<Real, DIM>;\n\n",
        p.switches.len(),
        p.inputs
    ));
    // a^n by binary powering, as the CPU's `f64::powi` (compiler-rt's `__powidf2`) does.
    out.push_str(
        "fn bk_powi(a_in: Real, n: i32) -> Real {\n    var a = a_in;\n    var b = n;\n    var r: Real = 1.0;\n    loop {\n        if ((b & 1) != 0) {\n            r *= a;\n        }\n        b /= 2;\n        if (b == 0) {\n            break;\n        }\n        a *= a;\n    }\n    if (n < 0) {\n        return 1.0 / r;\n    }\n    return r;\n}\n\n",
    );

    // energy
    let energy = match p.energy {
        Some(e) => e.clone(),
        None => Resolved::Const(0.0),
    };
    let defs = lets(scope, std::slice::from_ref(&energy), "    ")?;
    out.push_str(&format!(
        "fn energy(x: State) -> Real {{\n{defs}    return {};\n}}\n\n",
        expr(&energy)?
    ));

    // switch_value
    out.push_str("fn switch_value(x: State, i: u32) -> Real {\n");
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

/// A literal of the f64 `v` (shortest round-trip digits, exact as a WGSL abstract float),
/// typed `Real` and parenthesised; constants that do not fit in f32 still build for the
/// f64 kernels, and the f32 ones refuse them when they are built.
fn literal(v: f64) -> Result<String, NoWgsl> {
    if !v.is_finite() {
        return Err(NoWgsl(format!("the constant {v} is not finite")));
    }
    Ok(format!("Real({v:?})"))
}

fn expr(r: &Resolved) -> Result<String, NoWgsl> {
    Ok(match r {
        Resolved::Const(v) => literal(*v)?,
        Resolved::State(i) => format!("x[{i}u]"),
        Resolved::Input(i) => format!("input({i}u)"),
        Resolved::Define(i) => format!("d_{i}"),
        Resolved::On(i) => format!(
            "select(Real(0.0), Real(1.0), (mode & {}u) != 0u)",
            1u32 << i
        ),
        Resolved::Neg(a) => format!("(-{})", expr(a)?),
        Resolved::Powi(a, n) => match n {
            0 => "Real(1.0)".to_string(),
            1 => expr(a)?,
            2 => {
                let a = expr(a)?;
                format!("({a} * {a})")
            }
            n => format!("bk_powi({}, {n})", expr(a)?),
        },
        Resolved::Bin(BinOp::Pow, a, b) => format!("m_pow({}, {})", expr(a)?, expr(b)?),
        Resolved::Bin(op, a, b) => format!("({} {} {})", expr(a)?, op.symbol(), expr(b)?),
        Resolved::Call(f, args) => {
            let a: Vec<String> = args.iter().map(expr).collect::<Result<_, _>>()?;
            match f {
                // Exact or correctly rounded in f64 as WGSL built-ins (the CPU's `abs`,
                // `sqrt`, `min`, `max`).
                Func::Abs | Func::Sqrt | Func::Min | Func::Max => {
                    format!("{}({})", f.name(), a.join(", "))
                }
                _ => format!("m_{}({})", f.name(), a.join(", ")),
            }
        }
    })
}
