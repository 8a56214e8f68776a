//! The WGSL piece of a system file (the interface of `shaders/system.wgsl`), generated
//! from the same resolved trees the CPU bytecode is compiled from.
//!
//! Generated names cannot collide with WGSL keywords or the kernels' own names: an
//! intermediate is `d_<index>`, a temporary `t_<index>`, a state `x[i]`, an input
//! `input(i)`, and the file's names appear only in comments. The piece is written in `Real`
//! (f64 or f32, the kernels' precision) with the elementary functions of
//! `shaders/math_f64.wgsl` (`m_sin`, ...), the same operations in the same order as the
//! CPU's bytecode. Constants (the folded parameters) are abstract-float literals with the
//! f64's shortest round-trip digits, exact in f64 (and rounded to f32 by the f32 kernels),
//! so a kernel reads no parameter buffer.

use std::fmt::Write;

use super::expr::BinOp;
use super::func::Func;
use super::scope::{Resolved, Scope};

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
pub fn generate(scope: &Scope, p: &Piece) -> Result<String, NoWgsl> {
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
    let mut body = Body::new("    ");
    body.lets(scope, std::slice::from_ref(&energy))?;
    let value = body.value(&energy)?;
    out.push_str(&format!(
        "fn energy(x: State) -> Real {{\n{}    return {value};\n}}\n\n",
        body.text
    ));

    // switch_value
    out.push_str("fn switch_value(x: State, i: u32) -> Real {\n");
    for (i, s) in p.switches.iter().enumerate() {
        let mut body = Body::new("        ");
        body.lets(scope, std::slice::from_ref(s))?;
        let value = body.value(s)?;
        out.push_str(&format!(
            "    if (i == {i}u) {{\n{}        return {value};\n    }}\n",
            body.text
        ));
    }
    out.push_str("    return 1.0;\n}\n\n");

    // rhs
    let mut body = Body::new("    ");
    body.lets(scope, p.rhs)?;
    let parts = p
        .rhs
        .iter()
        .map(|r| body.value(r))
        .collect::<Result<Vec<_>, _>>()?;
    out.push_str(&format!(
        "fn rhs(x: State, mode: u32) -> State {{\n{}    return State({});\n}}\n",
        body.text,
        parts.join(", ")
    ));
    Ok(out)
}

/// Deepest nesting of parentheses and calls in one generated WGSL expression; a deeper
/// subtree is bound to a `let` first. naga's WGSL parser refuses expressions nested about
/// 200 deep ("Parser recursion limit exceeded"), and system-file expressions may nest
/// [`super::expr::MAX_DEPTH`] deep.
const MAX_WGSL_NESTING: usize = 32;

/// The statements of one function body: the `let`s of the intermediates and of the
/// temporaries that keep each expression's nesting under [`MAX_WGSL_NESTING`].
struct Body {
    text: String,
    indent: &'static str,
    temps: usize,
}

impl Body {
    fn new(indent: &'static str) -> Self {
        Self {
            text: String::new(),
            indent,
            temps: 0,
        }
    }

    /// `let d_i = ...;` for every intermediate the roots read, in dependency order.
    fn lets(&mut self, scope: &Scope, roots: &[Resolved]) -> Result<(), NoWgsl> {
        for i in scope.needed_defs(roots) {
            let r = scope
                .resolved_def(i)
                .expect("needed definitions are resolved");
            let value = self.value(r)?;
            let name = &scope.defs()[i].name;
            self.text
                .push_str(&format!("{}let d_{i} = {value}; // {name}\n", self.indent));
        }
        Ok(())
    }

    /// `r` as one WGSL expression, after the `let`s it needs.
    fn value(&mut self, r: &Resolved) -> Result<String, NoWgsl> {
        Ok(self.expr(r)?.0)
    }

    /// Binds `text` to a new temporary and returns its name.
    fn bind(&mut self, text: String) -> String {
        let name = format!("t_{}", self.temps);
        self.temps += 1;
        self.text
            .push_str(&format!("{}let {name} = {text};\n", self.indent));
        name
    }

    /// `r` as WGSL, with its nesting depth (0 for a name or a literal).
    fn expr(&mut self, r: &Resolved) -> Result<(String, usize), NoWgsl> {
        let (text, depth) = match r {
            Resolved::Const(v) => (literal(*v)?, 1),
            Resolved::State(i) => (format!("x[{i}u]"), 0),
            Resolved::Input(i) => (format!("input({i}u)"), 1),
            Resolved::Define(i) => (format!("d_{i}"), 0),
            Resolved::On(i) => (
                format!(
                    "select(Real(0.0), Real(1.0), (mode & {}u) != 0u)",
                    1u32 << i
                ),
                2,
            ),
            Resolved::Neg(a) => {
                let (a, d) = self.expr(a)?;
                (format!("(-{a})"), d + 1)
            }
            Resolved::Powi(a, n) => match n {
                0 => ("Real(1.0)".to_string(), 1),
                1 => self.expr(a)?,
                2 => {
                    // `a` is written twice: a name, so the text does not double per level.
                    let (a, d) = self.expr(a)?;
                    let a = if d == 0 { a } else { self.bind(a) };
                    (format!("({a} * {a})"), 1)
                }
                n => {
                    let (a, d) = self.expr(a)?;
                    (format!("bk_powi({a}, {n})"), d + 1)
                }
            },
            Resolved::Bin(op, a, b) => {
                let ((a, da), (b, db)) = (self.expr(a)?, self.expr(b)?);
                let depth = da.max(db) + 1;
                match op {
                    BinOp::Pow => (format!("m_pow({a}, {b})"), depth),
                    op => (format!("({a} {} {b})", op.symbol()), depth),
                }
            }
            Resolved::Call(f, args) => {
                let mut texts = Vec::with_capacity(args.len());
                let mut depth = 0;
                for a in args {
                    let (t, d) = self.expr(a)?;
                    depth = depth.max(d);
                    texts.push(t);
                }
                let name = match f {
                    // Exact or correctly rounded in f64 as WGSL built-ins (the CPU's `abs`,
                    // `sqrt`, `min`, `max`).
                    Func::Abs | Func::Sqrt | Func::Min | Func::Max => f.name().to_string(),
                    _ => format!("m_{}", f.name()),
                };
                (format!("{name}({})", texts.join(", ")), depth + 1)
            }
        };
        if depth >= MAX_WGSL_NESTING {
            Ok((self.bind(text), 0))
        } else {
            Ok((text, depth))
        }
    }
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
