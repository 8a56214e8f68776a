//! Name resolution, constant folding and the compiled (register bytecode) form of a system
//! file's expressions.
//!
//! Every expression is resolved once against the file's names into a [`Resolved`] tree:
//! parameters and anything computed from them alone are folded to constants (in f64, with
//! the same operations the bytecode runs, so a folded value is what the evaluation would
//! give), `x^n` with a constant integer `n` becomes an integer power, and named
//! intermediates stay shared nodes. A [`Program`] is a list of resolved roots compiled into
//! straight-line code over registers in static single assignment form: instruction `i`
//! writes register `i` and reads only earlier registers, each intermediate is computed
//! once per call, and evaluation is one pass over the instructions with no allocation.

use std::cell::RefCell;
use std::collections::HashMap;

use super::expr::{BinOp, Expr, Node, Span};
use crate::system::{Lanes, Mode, LANES};

/// A function of the expression language.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Func {
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sinh,
    Cosh,
    Tanh,
    Exp,
    Log,
    Log2,
    Log10,
    Sqrt,
    Cbrt,
    Abs,
    Radians,
    Degrees,
    Atan2,
    Min,
    Max,
    Hypot,
    Pow,
}

impl Func {
    /// Every function, with its name in files.
    pub const ALL: [(&'static str, Func); 23] = [
        ("sin", Func::Sin),
        ("cos", Func::Cos),
        ("tan", Func::Tan),
        ("asin", Func::Asin),
        ("acos", Func::Acos),
        ("atan", Func::Atan),
        ("sinh", Func::Sinh),
        ("cosh", Func::Cosh),
        ("tanh", Func::Tanh),
        ("exp", Func::Exp),
        ("log", Func::Log),
        ("log2", Func::Log2),
        ("log10", Func::Log10),
        ("sqrt", Func::Sqrt),
        ("cbrt", Func::Cbrt),
        ("abs", Func::Abs),
        ("radians", Func::Radians),
        ("degrees", Func::Degrees),
        ("atan2", Func::Atan2),
        ("min", Func::Min),
        ("max", Func::Max),
        ("hypot", Func::Hypot),
        ("pow", Func::Pow),
    ];

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().find(|(n, _)| *n == name).map(|&(_, f)| f)
    }

    pub fn name(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, f)| *f == self)
            .map(|(n, _)| *n)
            .expect("every function is in ALL")
    }

    /// Number of arguments.
    pub fn arity(self) -> usize {
        match self {
            Self::Atan2 | Self::Min | Self::Max | Self::Hypot | Self::Pow => 2,
            _ => 1,
        }
    }

    /// The function on f64, as Rust's `f64` computes it (`log` is the natural logarithm,
    /// `atan2(y, x)` the angle of `(x, y)`).
    #[inline]
    pub fn eval1(self, a: f64) -> f64 {
        match self {
            Self::Sin => a.sin(),
            Self::Cos => a.cos(),
            Self::Tan => a.tan(),
            Self::Asin => a.asin(),
            Self::Acos => a.acos(),
            Self::Atan => a.atan(),
            Self::Sinh => a.sinh(),
            Self::Cosh => a.cosh(),
            Self::Tanh => a.tanh(),
            Self::Exp => a.exp(),
            Self::Log => a.ln(),
            Self::Log2 => a.log2(),
            Self::Log10 => a.log10(),
            Self::Sqrt => a.sqrt(),
            Self::Cbrt => a.cbrt(),
            Self::Abs => a.abs(),
            Self::Radians => a.to_radians(),
            Self::Degrees => a.to_degrees(),
            Self::Atan2 | Self::Min | Self::Max | Self::Hypot | Self::Pow => f64::NAN,
        }
    }

    #[inline]
    pub fn eval2(self, a: f64, b: f64) -> f64 {
        match self {
            Self::Atan2 => a.atan2(b),
            Self::Min => a.min(b),
            Self::Max => a.max(b),
            Self::Hypot => a.hypot(b),
            Self::Pow => a.powf(b),
            _ => f64::NAN,
        }
    }
}

/// `f` on every lane: one dispatch per instruction, not per lane.
#[inline]
fn lanes1(a: &Lanes, f: impl Fn(f64) -> f64) -> Lanes {
    std::array::from_fn(|l| f(a[l]))
}

#[inline]
fn lanes2(a: &Lanes, b: &Lanes, f: impl Fn(f64, f64) -> f64) -> Lanes {
    std::array::from_fn(|l| f(a[l], b[l]))
}

impl Func {
    /// [`Func::eval1`] on every lane, the match taken once.
    #[inline]
    fn eval1_lanes(self, a: &Lanes) -> Lanes {
        match self {
            Self::Sin => lanes1(a, f64::sin),
            Self::Cos => lanes1(a, f64::cos),
            Self::Sqrt => lanes1(a, f64::sqrt),
            Self::Abs => lanes1(a, f64::abs),
            Self::Exp => lanes1(a, f64::exp),
            Self::Tanh => lanes1(a, f64::tanh),
            f => lanes1(a, |v| f.eval1(v)),
        }
    }

    /// [`Func::eval2`] on every lane, the match taken once.
    #[inline]
    fn eval2_lanes(self, a: &Lanes, b: &Lanes) -> Lanes {
        match self {
            Self::Min => lanes2(a, b, f64::min),
            Self::Max => lanes2(a, b, f64::max),
            Self::Atan2 => lanes2(a, b, f64::atan2),
            f => lanes2(a, b, |x, y| f.eval2(x, y)),
        }
    }
}

/// A constant that names the mode's switch: `on(s)` is 1 when switch `s` is on in the
/// frozen mode of the step, 0 otherwise.
pub const ON: &str = "on";
/// The one predefined constant.
pub const PI: &str = "pi";

/// A resolved expression.
#[derive(Debug, Clone, PartialEq)]
pub enum Resolved {
    Const(f64),
    State(usize),
    Input(usize),
    /// A named intermediate (index into [`Scope`]'s definitions) that is not constant.
    Define(usize),
    /// The mode bit of switch `i`, as 0 or 1.
    On(usize),
    Neg(Box<Resolved>),
    Bin(BinOp, Box<Resolved>, Box<Resolved>),
    Powi(Box<Resolved>, i32),
    Call(Func, Vec<Resolved>),
}

impl Resolved {
    fn as_const(&self) -> Option<f64> {
        match self {
            Self::Const(v) => Some(*v),
            _ => None,
        }
    }
}

/// `a op b` on f64, as the bytecode computes it.
#[inline]
fn bin(op: BinOp, a: f64, b: f64) -> f64 {
    match op {
        BinOp::Add => a + b,
        BinOp::Sub => a - b,
        BinOp::Mul => a * b,
        BinOp::Div => a / b,
        BinOp::Pow => a.powf(b),
    }
}

/// Integer powers up to this magnitude are `powi` (exact repeated products); others `powf`.
const MAX_POWI: f64 = 64.0;

/// An error in one expression: which one (an index the caller gave), where in its text.
#[derive(Debug, Clone, PartialEq)]
pub struct ExprError {
    pub source: usize,
    pub offset: usize,
    pub message: String,
}

/// What a name stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Sym {
    State(usize),
    Input(usize),
    Def(usize),
}

/// Whether a definition must be constant (a parameter) or may use the state (an
/// intermediate).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DefKind {
    Parameter,
    Intermediate,
}

/// A named definition: a parameter or an intermediate, with the expression that gives it.
#[derive(Debug, Clone)]
pub struct Def {
    pub name: String,
    pub kind: DefKind,
    pub expr: Expr,
    /// Index of its text among the caller's sources (for errors).
    pub source: usize,
}

/// What a resolved tree reads.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Uses {
    pub state: bool,
    pub input: bool,
    pub mode: bool,
}

impl Uses {
    fn or(self, o: Uses) -> Uses {
        Uses {
            state: self.state || o.state,
            input: self.input || o.input,
            mode: self.mode || o.mode,
        }
    }
}

#[derive(Debug, Clone)]
enum DefState {
    Todo,
    Active,
    Done(Resolved, Uses),
}

/// The names of a file and their resolved definitions.
#[derive(Debug, Clone)]
pub struct Scope {
    n_states: usize,
    n_inputs: usize,
    names: HashMap<String, Sym>,
    defs: Vec<Def>,
    state: Vec<DefState>,
    /// Switch `i` is definition `switches[i]`.
    switches: Vec<usize>,
    /// The definitions being resolved, innermost last (for cycle messages).
    stack: Vec<usize>,
}

impl Scope {
    /// A scope over the states, the inputs and the definitions. Names must be unique and
    /// none may be a function's; the caller checks that first (it knows where each name is
    /// written).
    pub fn new(states: &[String], inputs: &[String], defs: Vec<Def>) -> Self {
        let mut names = HashMap::new();
        for (i, s) in states.iter().enumerate() {
            names.insert(s.clone(), Sym::State(i));
        }
        for (i, s) in inputs.iter().enumerate() {
            names.insert(s.clone(), Sym::Input(i));
        }
        for (i, d) in defs.iter().enumerate() {
            names.insert(d.name.clone(), Sym::Def(i));
        }
        let n = defs.len();
        Self {
            n_states: states.len(),
            n_inputs: inputs.len(),
            names,
            defs,
            state: vec![DefState::Todo; n],
            switches: Vec::new(),
            stack: Vec::new(),
        }
    }

    /// Declares the switching functions, by definition name, in mode-bit order.
    pub fn set_switches(&mut self, defs: Vec<usize>) {
        self.switches = defs;
    }

    /// The definition called `name`, if any.
    pub fn def_index(&self, name: &str) -> Option<usize> {
        match self.names.get(name) {
            Some(Sym::Def(i)) => Some(*i),
            _ => None,
        }
    }

    pub fn defs(&self) -> &[Def] {
        &self.defs
    }

    /// The resolved tree of definition `i` (resolved on first use, after the definitions
    /// it reads).
    pub fn def(&mut self, i: usize) -> Result<(Resolved, Uses), ExprError> {
        if let DefState::Todo = self.state[i] {
            self.settle(i)?;
        }
        match &self.state[i] {
            DefState::Done(r, u) => Ok((r.clone(), *u)),
            _ => Err(self.cycle(i)),
        }
    }

    /// Resolves definition `root` and every definition it reads, each after those it reads,
    /// by a depth-first walk with its own stack: a chain of 10,000 definitions costs no
    /// call stack, and resolving one definition then meets only resolved names.
    fn settle(&mut self, root: usize) -> Result<(), ExprError> {
        self.state[root] = DefState::Active;
        self.stack.push(root);
        let mut frames = vec![(root, self.dependencies(root), 0)];
        while let Some((d, deps, next)) = frames.last_mut() {
            if let Some(&j) = deps.get(*next) {
                *next += 1;
                match self.state[j] {
                    DefState::Done(..) => {}
                    DefState::Active => return Err(self.cycle(j)),
                    DefState::Todo => {
                        self.state[j] = DefState::Active;
                        self.stack.push(j);
                        let deps = self.dependencies(j);
                        frames.push((j, deps, 0));
                    }
                }
            } else {
                let d = *d;
                frames.pop();
                self.finish(d)?;
                self.stack.pop();
            }
        }
        Ok(())
    }

    /// The definitions definition `i`'s text names, in the order written (the name inside
    /// `on(...)` is a switch's mode bit, not a read of its value).
    fn dependencies(&self, i: usize) -> Vec<usize> {
        let mut out = Vec::new();
        let mut todo = vec![&self.defs[i].expr];
        while let Some(e) = todo.pop() {
            match &e.node {
                Node::Name(n) => {
                    if let Some(Sym::Def(j)) = self.names.get(n.as_str()) {
                        out.push(*j);
                    }
                }
                Node::Num(_) => {}
                Node::Neg(a) => todo.push(a),
                Node::Bin(_, a, b) => {
                    todo.push(b);
                    todo.push(a);
                }
                Node::Call(f, args) if f == ON && args.len() == 1 => {
                    if !matches!(args[0].node, Node::Name(_)) {
                        todo.push(&args[0]);
                    }
                }
                Node::Call(_, args) => todo.extend(args.iter().rev()),
            }
        }
        out
    }

    /// Resolves definition `i`, whose dependencies are resolved.
    fn finish(&mut self, i: usize) -> Result<(), ExprError> {
        let expr = self.defs[i].expr.clone();
        let source = self.defs[i].source;
        let (r, uses) = self.resolve(&expr, source)?;
        let d = &self.defs[i];
        if d.kind == DefKind::Parameter && r.as_const().is_none() {
            let what = if uses.state {
                "the state"
            } else if uses.input {
                "an input"
            } else {
                "the mode"
            };
            return Err(ExprError {
                source,
                offset: 0,
                message: format!(
                    "parameter `{}` depends on {what}: parameters are constants (move it to [define])",
                    d.name
                ),
            });
        }
        self.state[i] = DefState::Done(r, uses);
        Ok(())
    }

    /// The error for definition `i`, met again while it is being resolved.
    fn cycle(&self, i: usize) -> ExprError {
        let start = self.stack.iter().position(|&j| j == i).unwrap_or(0);
        let mut chain: Vec<&str> = self.stack[start..]
            .iter()
            .map(|&j| self.defs[j].name.as_str())
            .collect();
        chain.push(&self.defs[i].name);
        let d = &self.defs[i];
        ExprError {
            source: d.source,
            offset: 0,
            message: format!(
                "`{}` is defined in terms of itself: {}",
                d.name,
                chain.join(" -> ")
            ),
        }
    }

    /// The value of a constant expression (a parameter, a bound, `dt`, `H_max`).
    pub fn constant(&mut self, e: &Expr, source: usize, what: &str) -> Result<f64, ExprError> {
        let (r, uses) = self.resolve(e, source)?;
        match r.as_const() {
            Some(v) => Ok(v),
            None => Err(ExprError {
                source,
                offset: e.span.0,
                message: format!(
                    "{what} must be a constant, but it depends on {}",
                    if uses.state {
                        "the state"
                    } else if uses.input {
                        "an input"
                    } else {
                        "the mode"
                    }
                ),
            }),
        }
    }

    fn err(&self, source: usize, span: Span, message: String) -> ExprError {
        ExprError {
            source,
            offset: span.0,
            message,
        }
    }

    /// Adds a constant name (the file's `h_max`, for its box); `false` when the name is
    /// taken.
    pub fn add_constant(&mut self, name: &str, value: f64, source: usize) -> bool {
        if self.names.contains_key(name) {
            return false;
        }
        self.names
            .insert(name.to_string(), Sym::Def(self.defs.len()));
        self.defs.push(Def {
            name: name.to_string(),
            kind: DefKind::Parameter,
            expr: Expr {
                node: Node::Num(value),
                span: (0, 0),
            },
            source,
        });
        self.state
            .push(DefState::Done(Resolved::Const(value), Uses::default()));
        true
    }

    /// Resolves `e` (from source `source`), folding constants.
    pub fn resolve(&mut self, e: &Expr, source: usize) -> Result<(Resolved, Uses), ExprError> {
        let none = Uses::default();
        let (r, uses) = match &e.node {
            Node::Num(v) => (Resolved::Const(*v), none),
            Node::Name(n) => match self.names.get(n.as_str()).copied() {
                Some(Sym::State(i)) => (
                    Resolved::State(i),
                    Uses {
                        state: true,
                        ..none
                    },
                ),
                Some(Sym::Input(i)) => (
                    Resolved::Input(i),
                    Uses {
                        input: true,
                        ..none
                    },
                ),
                Some(Sym::Def(i)) => {
                    let (r, u) = self.def(i)?;
                    match r {
                        Resolved::Const(v) => (Resolved::Const(v), u),
                        _ => (Resolved::Define(i), u),
                    }
                }
                None if n == PI => (Resolved::Const(std::f64::consts::PI), none),
                None if n == ON || Func::from_name(n).is_some() => {
                    return Err(self.err(
                        source,
                        e.span,
                        format!("`{n}` is a function: call it, `{n}(...)`"),
                    ))
                }
                None => {
                    return Err(self.err(source, e.span, format!("unknown name `{n}`")));
                }
            },
            Node::Neg(a) => {
                let (a, u) = self.resolve(a, source)?;
                match a.as_const() {
                    Some(v) => (Resolved::Const(-v), u),
                    None => (Resolved::Neg(Box::new(a)), u),
                }
            }
            Node::Bin(op, a, b) => {
                let (ra, ua) = self.resolve(a, source)?;
                let (rb, ub) = self.resolve(b, source)?;
                let uses = ua.or(ub);
                if *op == BinOp::Div && rb.as_const() == Some(0.0) {
                    return Err(self.err(
                        source,
                        b.span,
                        format!("division by zero: `{}` is 0", b.brief()),
                    ));
                }
                match (ra.as_const(), rb.as_const(), op) {
                    (_, Some(n), BinOp::Pow) if n.fract() == 0.0 && n.abs() <= MAX_POWI => {
                        match ra.as_const() {
                            Some(x) => (Resolved::Const(x.powi(n as i32)), uses),
                            None => (Resolved::Powi(Box::new(ra), n as i32), uses),
                        }
                    }
                    (Some(x), Some(y), _) => (Resolved::Const(bin(*op, x, y)), uses),
                    _ => (Resolved::Bin(*op, Box::new(ra), Box::new(rb)), uses),
                }
            }
            Node::Call(name, args) => self.call(e, name, args, source)?,
        };
        if let Resolved::Const(v) = r {
            if !v.is_finite() {
                return Err(self.err(
                    source,
                    e.span,
                    format!(
                        "`{}` is not finite ({v}) for the file's parameters",
                        e.brief()
                    ),
                ));
            }
        }
        Ok((r, uses))
    }

    fn call(
        &mut self,
        e: &Expr,
        name: &str,
        args: &[Expr],
        source: usize,
    ) -> Result<(Resolved, Uses), ExprError> {
        if name == ON {
            let switch = match args {
                [Expr {
                    node: Node::Name(n),
                    ..
                }] => self
                    .def_index(n)
                    .and_then(|d| self.switches.iter().position(|&s| s == d)),
                _ => None,
            };
            return match switch {
                Some(i) => Ok((
                    Resolved::On(i),
                    Uses {
                        mode: true,
                        ..Uses::default()
                    },
                )),
                None => Err(self.err(
                    source,
                    e.span,
                    format!(
                        "`on` takes the name of a switching function (one of `switches`: {})",
                        self.switch_names()
                    ),
                )),
            };
        }
        let Some(f) = Func::from_name(name) else {
            return Err(self.err(
                source,
                e.span,
                format!(
                    "unknown function `{name}` (known: {}, on)",
                    Func::ALL.map(|(n, _)| n).join(", ")
                ),
            ));
        };
        if args.len() != f.arity() {
            return Err(self.err(
                source,
                e.span,
                format!(
                    "`{name}` takes {} argument{}, found {}",
                    f.arity(),
                    if f.arity() == 1 { "" } else { "s" },
                    args.len()
                ),
            ));
        }
        let mut uses = Uses::default();
        let mut rs = Vec::with_capacity(args.len());
        for a in args {
            let (r, u) = self.resolve(a, source)?;
            uses = uses.or(u);
            rs.push(r);
        }
        let consts: Option<Vec<f64>> = rs.iter().map(Resolved::as_const).collect();
        Ok(match consts.as_deref() {
            Some([a]) => (Resolved::Const(f.eval1(*a)), uses),
            Some([a, b]) => (Resolved::Const(f.eval2(*a, *b)), uses),
            _ => (Resolved::Call(f, rs), uses),
        })
    }

    fn switch_names(&self) -> String {
        if self.switches.is_empty() {
            return "none declared".into();
        }
        self.switches
            .iter()
            .map(|&d| format!("`{}`", self.defs[d].name))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The definitions `roots` read, directly or through others, each after those it
    /// reads (the order to compute them in). A depth-first walk with its own stack, so a
    /// long chain of definitions costs no call stack.
    pub fn needed_defs(&self, roots: &[Resolved]) -> Vec<usize> {
        let mut order = Vec::new();
        let mut seen = vec![false; self.defs.len()];
        for r in roots {
            let mut frames: Vec<(Option<usize>, Vec<usize>, usize)> =
                vec![(None, defines_in(r), 0)];
            while let Some((d, deps, next)) = frames.last_mut() {
                if let Some(&j) = deps.get(*next) {
                    *next += 1;
                    if !seen[j] {
                        seen[j] = true;
                        let deps = self.resolved_def(j).map(defines_in).unwrap_or_default();
                        frames.push((Some(j), deps, 0));
                    }
                } else {
                    if let Some(d) = *d {
                        order.push(d);
                    }
                    frames.pop();
                }
            }
        }
        order
    }

    /// The resolved tree of a definition already resolved.
    pub fn resolved_def(&self, i: usize) -> Option<&Resolved> {
        match &self.state[i] {
            DefState::Done(r, _) => Some(r),
            _ => None,
        }
    }
}

/// The intermediates `r` reads directly, in the order written.
fn defines_in(r: &Resolved) -> Vec<usize> {
    let mut out = Vec::new();
    let mut todo = vec![r];
    while let Some(r) = todo.pop() {
        match r {
            Resolved::Define(i) => out.push(*i),
            Resolved::Neg(a) | Resolved::Powi(a, _) => todo.push(a),
            Resolved::Bin(_, a, b) => {
                todo.push(b);
                todo.push(a);
            }
            Resolved::Call(_, args) => todo.extend(args.iter().rev()),
            Resolved::Const(_) | Resolved::State(_) | Resolved::Input(_) | Resolved::On(_) => {}
        }
    }
    out
}

/// One instruction. The registers are `[states | inputs | constants | results]`: the
/// first three are copied in before the run, and instruction `i` writes result `i`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Inst {
    On(u32),
    Neg(u32),
    Add(u32, u32),
    Sub(u32, u32),
    Mul(u32, u32),
    Div(u32, u32),
    /// `a * a`, which is `a.powi(2)` bit for bit without the call.
    Sq(u32),
    Powf(u32, u32),
    Powi(u32, i32),
    F1(Func, u32),
    F2(Func, u32, u32),
    /// `a * b + c`: a product read once, by a sum (two roundings, as the pair it
    /// replaces; [`fuse`]).
    MulAdd(u32, u32, u32),
    /// `a * a + c`.
    SqAdd(u32, u32),
    /// `a * b - c`.
    MulSub(u32, u32, u32),
    /// `c - a * b`.
    SubMul(u32, u32, u32),
}

/// Straight-line code computing several outputs from `(x, u, mode)`.
#[derive(Debug, Clone)]
pub struct Program {
    dim: usize,
    inputs: usize,
    consts: Vec<f64>,
    /// `consts`, each on every lane.
    const_lanes: Vec<Lanes>,
    /// Which program this is, for the per-thread lane registers (a clone is the same
    /// program: the same constants).
    id: u64,
    code: Vec<Inst>,
    outputs: Vec<u32>,
}

/// Most registers of a program run on the fixed register array (a power of two).
const SMALL: usize = 1024;

/// Lane register files kept per thread (a system's right-hand side, switches and energy,
/// and one more).
const LANE_FILES: usize = 4;

/// Ids of compiled programs.
static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

thread_local! {
    /// Registers of [`Program::run`], one buffer per thread, grown to the largest program.
    static REGISTERS: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
    /// Registers of [`Program::run`] for programs of at most [`SMALL`] registers: a fixed
    /// array indexed through a mask, so the loop has no bounds checks.
    static SMALL_REGISTERS: RefCell<[f64; SMALL]> = const { RefCell::new([0.0; SMALL]) };
    /// Registers of [`Program::run_lanes`]: one file per program (the last
    /// [`LANE_FILES`] run on the thread), whose constants are loaded once.
    static LANE_REGISTERS: RefCell<Vec<(u64, Vec<Lanes>)>> = const { RefCell::new(Vec::new()) };
}

impl Program {
    /// Compiles `roots` (resolved in `scope`).
    pub fn compile(scope: &Scope, roots: &[Resolved]) -> Self {
        // The intermediates first, each after those it reads, so neither pass below
        // follows a definition into another (a long chain costs no call stack).
        let order = scope.needed_defs(roots);
        let trees: Vec<&Resolved> = order
            .iter()
            .map(|&i| {
                scope
                    .resolved_def(i)
                    .expect("a Define node refers to a resolved definition")
            })
            .collect();
        let mut consts = Vec::new();
        let mut const_index = HashMap::new();
        for r in trees.iter().copied().chain(roots) {
            collect_consts(r, &mut consts, &mut const_index);
        }
        let (dim, inputs) = (scope.n_states, scope.n_inputs);
        let mut c = Compiler {
            code: Vec::new(),
            base: (dim + inputs + consts.len()) as u32,
            dim: dim as u32,
            inputs: inputs as u32,
            const_index,
            memo: HashMap::new(),
            defs: HashMap::new(),
        };
        for (&i, r) in order.iter().zip(&trees) {
            let reg = c.emit(r);
            c.defs.insert(i, reg);
        }
        let outputs: Vec<u32> = roots.iter().map(|r| c.emit(r)).collect();
        let base = c.base;
        let (code, outputs) = fuse(c.code, outputs, base);
        Self {
            dim,
            inputs,
            const_lanes: consts.iter().map(|&v| [v; LANES]).collect(),
            id: NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            consts,
            code,
            outputs,
        }
    }

    /// Number of outputs.
    pub fn len(&self) -> usize {
        self.outputs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.outputs.is_empty()
    }

    /// Number of instructions (operations per call).
    pub fn instructions(&self) -> usize {
        self.code.len()
    }

    fn registers(&self) -> usize {
        self.dim + self.inputs + self.consts.len() + self.code.len()
    }

    /// The outputs at state `x`, input `u` (zeros for the autonomous system) and `mode`,
    /// into `out` (`out.len() == self.len()`).
    #[inline]
    pub fn run(&self, x: &[f64], u: &[f64], mode: Mode, out: &mut [f64]) {
        if self.registers() <= SMALL {
            return SMALL_REGISTERS.with(|r| self.run_small(&mut r.borrow_mut(), x, u, mode, out));
        }
        REGISTERS.with(|r| {
            let mut r = r.borrow_mut();
            let n = self.registers();
            if r.len() < n {
                r.resize(n, 0.0);
            }
            self.run_in(&mut r[..n], x, u, mode, out)
        })
    }

    /// [`Program::run_in`] on the fixed array: every index is below [`SMALL`] (the program
    /// has at most that many registers), and the mask says so to the compiler.
    #[inline]
    fn run_small(&self, r: &mut [f64; SMALL], x: &[f64], u: &[f64], mode: Mode, out: &mut [f64]) {
        let (d, p, k) = (self.dim, self.inputs, self.consts.len());
        r[..d].copy_from_slice(&x[..d]);
        r[d..d + p].copy_from_slice(&u[..p]);
        r[d + p..d + p + k].copy_from_slice(&self.consts);
        let base = d + p + k;
        // Four dispatch sites instead of one: each sees a quarter of the program, whose
        // targets the branch predictor learns far better than the whole sequence at one.
        let mut quads = self.code.chunks_exact(4);
        let mut i = base;
        for q in &mut quads {
            for (j, &inst) in q.iter().enumerate() {
                r[(i + j) & MASK] = eval(inst, |a| r[a as usize & MASK], mode);
            }
            i += 4;
        }
        for &inst in quads.remainder() {
            r[i & MASK] = eval(inst, |a| r[a as usize & MASK], mode);
            i += 1;
        }
        for (o, &k) in out.iter_mut().zip(&self.outputs) {
            *o = r[k as usize & MASK];
        }
    }

    #[inline]
    fn run_in(&self, r: &mut [f64], x: &[f64], u: &[f64], mode: Mode, out: &mut [f64]) {
        let (d, p, k) = (self.dim, self.inputs, self.consts.len());
        r[..d].copy_from_slice(&x[..d]);
        r[d..d + p].copy_from_slice(&u[..p]);
        r[d + p..d + p + k].copy_from_slice(&self.consts);
        let base = d + p + k;
        for (i, &inst) in self.code.iter().enumerate() {
            r[base + i] = eval(inst, |a| r[a as usize], mode);
        }
        for (o, &k) in out.iter_mut().zip(&self.outputs) {
            *o = r[k as usize];
        }
    }
}

impl Program {
    /// The outputs of [`LANES`] states at once, coordinate-major (`x[c][l]`, `u[j][l]`,
    /// `out[k][l]`), lane `l` in mode `modes[l]`: each instruction runs over the lanes, so
    /// its dispatch is paid once per [`LANES`] states. Lane by lane the same f64 operations
    /// as [`Program::run`], so the same values bit for bit.
    #[inline]
    pub fn run_lanes(&self, x: &[Lanes], u: &[Lanes], modes: &[Mode; LANES], out: &mut [Lanes]) {
        LANE_REGISTERS.with(|files| {
            let mut files = files.borrow_mut();
            let at = match files.iter().position(|(id, _)| *id == self.id) {
                Some(at) => at,
                None => {
                    if files.len() == LANE_FILES {
                        files.remove(0);
                    }
                    let (d, p, k) = (self.dim, self.inputs, self.consts.len());
                    let mut r = vec![[0.0; LANES]; self.registers()];
                    r[d + p..d + p + k].copy_from_slice(&self.const_lanes);
                    files.push((self.id, r));
                    files.len() - 1
                }
            };
            self.run_lanes_in(&mut files[at].1, x, u, modes, out)
        })
    }

    #[inline]
    fn run_lanes_in(
        &self,
        r: &mut [Lanes],
        x: &[Lanes],
        u: &[Lanes],
        modes: &[Mode; LANES],
        out: &mut [Lanes],
    ) {
        // The constants are in place since the file was made (`run_lanes`).
        let (d, p, k) = (self.dim, self.inputs, self.consts.len());
        r[..d].copy_from_slice(&x[..d]);
        r[d..d + p].copy_from_slice(&u[..p]);
        let base = d + p + k;
        for (i, inst) in self.code.iter().enumerate() {
            let v = match *inst {
                Inst::On(b) => {
                    std::array::from_fn(|l| if modes[l] & (1 << b) != 0 { 1.0 } else { 0.0 })
                }
                Inst::Neg(a) => lanes1(&r[a as usize], |a| -a),
                Inst::Add(a, b) => lanes2(&r[a as usize], &r[b as usize], |a, b| a + b),
                Inst::Sub(a, b) => lanes2(&r[a as usize], &r[b as usize], |a, b| a - b),
                Inst::Mul(a, b) => lanes2(&r[a as usize], &r[b as usize], |a, b| a * b),
                Inst::Div(a, b) => lanes2(&r[a as usize], &r[b as usize], |a, b| a / b),
                Inst::Sq(a) => lanes1(&r[a as usize], |a| a * a),
                Inst::Powf(a, b) => lanes2(&r[a as usize], &r[b as usize], f64::powf),
                Inst::Powi(a, n) => lanes1(&r[a as usize], |a| a.powi(n)),
                Inst::F1(f, a) => f.eval1_lanes(&r[a as usize]),
                Inst::F2(f, a, b) => f.eval2_lanes(&r[a as usize], &r[b as usize]),
                Inst::MulAdd(a, b, c) => {
                    let (a, b, c) = (&r[a as usize], &r[b as usize], &r[c as usize]);
                    std::array::from_fn(|l| a[l] * b[l] + c[l])
                }
                Inst::SqAdd(a, c) => lanes2(&r[a as usize], &r[c as usize], |a, c| a * a + c),
                Inst::MulSub(a, b, c) => {
                    let (a, b, c) = (&r[a as usize], &r[b as usize], &r[c as usize]);
                    std::array::from_fn(|l| a[l] * b[l] - c[l])
                }
                Inst::SubMul(a, b, c) => {
                    let (a, b, c) = (&r[a as usize], &r[b as usize], &r[c as usize]);
                    std::array::from_fn(|l| c[l] - a[l] * b[l])
                }
            };
            r[base + i] = v;
        }
        for (o, &k) in out.iter_mut().zip(&self.outputs) {
            *o = r[k as usize];
        }
    }
}

const MASK: usize = SMALL - 1;

/// One instruction, its operands read through `at`.
#[inline(always)]
fn eval(inst: Inst, at: impl Fn(u32) -> f64, mode: Mode) -> f64 {
    match inst {
        Inst::On(b) => {
            if mode & (1 << b) != 0 {
                1.0
            } else {
                0.0
            }
        }
        Inst::Neg(a) => -at(a),
        Inst::Add(a, b) => at(a) + at(b),
        Inst::Sub(a, b) => at(a) - at(b),
        Inst::Mul(a, b) => at(a) * at(b),
        Inst::Div(a, b) => at(a) / at(b),
        Inst::Sq(a) => at(a) * at(a),
        Inst::Powf(a, b) => at(a).powf(at(b)),
        Inst::Powi(a, n) => at(a).powi(n),
        Inst::F1(f, a) => f.eval1(at(a)),
        Inst::F2(f, a, b) => f.eval2(at(a), at(b)),
        Inst::MulAdd(a, b, c) => at(a) * at(b) + at(c),
        Inst::SqAdd(a, c) => at(a) * at(a) + at(c),
        Inst::MulSub(a, b, c) => at(a) * at(b) - at(c),
        Inst::SubMul(a, b, c) => at(c) - at(a) * at(b),
    }
}

impl Inst {
    /// The registers it reads, mutably (for renumbering).
    fn operands_mut(&mut self) -> Vec<&mut u32> {
        match self {
            Inst::On(_) => vec![],
            Inst::Neg(a) | Inst::Sq(a) | Inst::Powi(a, _) | Inst::F1(_, a) => vec![a],
            Inst::Add(a, b)
            | Inst::Sub(a, b)
            | Inst::Mul(a, b)
            | Inst::Div(a, b)
            | Inst::Powf(a, b)
            | Inst::F2(_, a, b)
            | Inst::SqAdd(a, b) => vec![a, b],
            Inst::MulAdd(a, b, c) | Inst::MulSub(a, b, c) | Inst::SubMul(a, b, c) => {
                vec![a, b, c]
            }
        }
    }
}

/// Fuses each product read only by one sum or difference into it (`a * b + c` as one
/// instruction: a quarter fewer dispatches on cable3), and renumbers the results. The
/// fused instruction computes the product, rounded, then the sum, rounded — the two
/// instructions' operations — and `c + p` is `p + c` in IEEE arithmetic, so every value
/// is unchanged bit for bit. Registers below `base` are inputs and constants.
fn fuse(mut code: Vec<Inst>, mut outputs: Vec<u32>, base: u32) -> (Vec<Inst>, Vec<u32>) {
    let result = |reg: u32| reg.checked_sub(base).map(|i| i as usize);
    let mut uses = vec![0usize; code.len()];
    for inst in code.iter_mut() {
        for a in inst.operands_mut() {
            if let Some(i) = result(*a) {
                uses[i] += 1;
            }
        }
    }
    for &o in &outputs {
        if let Some(i) = result(o) {
            uses[i] += 1;
        }
    }
    let mut dead = vec![false; code.len()];
    for i in 0..code.len() {
        // A product (or square) at `reg`, read by this instruction alone and not fused yet.
        let single = |reg: u32, dead: &[bool]| {
            result(reg)
                .filter(|&j| uses[j] == 1 && !dead[j])
                .and_then(|j| match code[j] {
                    Inst::Mul(a, b) => Some((j, a, Some(b))),
                    Inst::Sq(a) => Some((j, a, None)),
                    _ => None,
                })
        };
        let fused = match code[i] {
            Inst::Add(x, y) => match (single(y, &dead), single(x, &dead)) {
                (Some((j, a, Some(b))), _) => Some((j, Inst::MulAdd(a, b, x))),
                (Some((j, a, None)), _) => Some((j, Inst::SqAdd(a, x))),
                (None, Some((j, a, Some(b)))) => Some((j, Inst::MulAdd(a, b, y))),
                (None, Some((j, a, None))) => Some((j, Inst::SqAdd(a, y))),
                (None, None) => None,
            },
            Inst::Sub(x, y) => match (single(x, &dead), single(y, &dead)) {
                (Some((j, a, b)), _) => Some((j, Inst::MulSub(a, b.unwrap_or(a), y))),
                (None, Some((j, a, b))) => Some((j, Inst::SubMul(a, b.unwrap_or(a), x))),
                (None, None) => None,
            },
            _ => None,
        };
        if let Some((j, inst)) = fused {
            dead[j] = true;
            code[i] = inst;
        }
    }
    // Renumber: live instruction `i` moves to `new[i]`.
    let mut new = vec![0u32; code.len()];
    let mut kept = Vec::with_capacity(code.len());
    for (i, mut inst) in code.into_iter().enumerate() {
        if dead[i] {
            continue;
        }
        for a in inst.operands_mut() {
            if let Some(j) = result(*a) {
                *a = base + new[j];
            }
        }
        new[i] = kept.len() as u32;
        kept.push(inst);
    }
    for o in &mut outputs {
        if let Some(j) = result(*o) {
            *o = base + new[j];
        }
    }
    (kept, outputs)
}

/// The constants `r` reads (not through the intermediates), each once, in first-use order.
fn collect_consts(r: &Resolved, consts: &mut Vec<f64>, index: &mut HashMap<u64, u32>) {
    match r {
        Resolved::Const(v) => {
            index.entry(v.to_bits()).or_insert_with(|| {
                consts.push(*v);
                (consts.len() - 1) as u32
            });
        }
        Resolved::Neg(a) | Resolved::Powi(a, _) => collect_consts(a, consts, index),
        Resolved::Bin(_, a, b) => {
            collect_consts(a, consts, index);
            collect_consts(b, consts, index);
        }
        Resolved::Call(_, args) => {
            for a in args {
                collect_consts(a, consts, index);
            }
        }
        Resolved::Define(_) | Resolved::State(_) | Resolved::Input(_) | Resolved::On(_) => {}
    }
}

struct Compiler {
    code: Vec<Inst>,
    /// Register of the first result.
    base: u32,
    dim: u32,
    inputs: u32,
    const_index: HashMap<u64, u32>,
    /// Mode bits already read.
    memo: HashMap<usize, u32>,
    /// Intermediates already computed.
    defs: HashMap<usize, u32>,
}

impl Compiler {
    fn push(&mut self, inst: Inst) -> u32 {
        self.code.push(inst);
        self.base + (self.code.len() - 1) as u32
    }

    fn emit(&mut self, r: &Resolved) -> u32 {
        match r {
            Resolved::Const(v) => self.dim + self.inputs + self.const_index[&v.to_bits()],
            Resolved::State(i) => *i as u32,
            Resolved::Input(i) => self.dim + *i as u32,
            Resolved::On(i) => {
                if let Some(&reg) = self.memo.get(i) {
                    return reg;
                }
                let reg = self.push(Inst::On(*i as u32));
                self.memo.insert(*i, reg);
                reg
            }
            Resolved::Define(i) => self.defs[i],
            Resolved::Neg(a) => {
                let a = self.emit(a);
                self.push(Inst::Neg(a))
            }
            Resolved::Powi(a, n) => {
                let a = self.emit(a);
                match n {
                    1 => a,
                    2 => self.push(Inst::Sq(a)),
                    n => self.push(Inst::Powi(a, *n)),
                }
            }
            Resolved::Bin(op, a, b) => {
                let (a, b) = (self.emit(a), self.emit(b));
                self.push(match op {
                    BinOp::Add => Inst::Add(a, b),
                    BinOp::Sub => Inst::Sub(a, b),
                    BinOp::Mul => Inst::Mul(a, b),
                    BinOp::Div => Inst::Div(a, b),
                    BinOp::Pow => Inst::Powf(a, b),
                })
            }
            Resolved::Call(f, args) => match args.as_slice() {
                [a] => {
                    let a = self.emit(a);
                    self.push(Inst::F1(*f, a))
                }
                [a, b] => {
                    let (a, b) = (self.emit(a), self.emit(b));
                    self.push(Inst::F2(*f, a, b))
                }
                _ => unreachable!("arity is checked when resolving"),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::expr::parse;
    use super::*;

    fn scope_with(params: &[(&str, &str)], defines: &[(&str, &str)]) -> Scope {
        let mut defs = Vec::new();
        for (kind, list) in [
            (DefKind::Parameter, params),
            (DefKind::Intermediate, defines),
        ] {
            for (name, text) in list {
                defs.push(Def {
                    name: name.to_string(),
                    kind,
                    expr: parse(text).unwrap(),
                    source: defs.len(),
                });
            }
        }
        Scope::new(
            &["x".to_string(), "y".to_string()],
            &["u".to_string()],
            defs,
        )
    }

    fn eval(scope: &mut Scope, text: &str, x: [f64; 2], u: f64) -> f64 {
        let (r, _) = scope.resolve(&parse(text).unwrap(), 0).unwrap();
        let p = Program::compile(scope, &[r]);
        let mut out = [0.0];
        p.run(&x, &[u], 0, &mut out);
        out[0]
    }

    /// Every function against f64's own, at points inside each one's domain.
    #[test]
    fn every_function_is_f64s() {
        let mut s = scope_with(&[], &[]);
        for (name, f) in Func::ALL {
            for &(a, b) in &[(0.3, 0.7), (-0.45, 2.5), (0.9, -1.25)] {
                let want = match f.arity() {
                    1 => f.eval1(a),
                    _ => f.eval2(a, b),
                };
                let reference = match name {
                    "sin" => a.sin(),
                    "cos" => a.cos(),
                    "tan" => a.tan(),
                    "asin" => a.asin(),
                    "acos" => a.acos(),
                    "atan" => a.atan(),
                    "sinh" => a.sinh(),
                    "cosh" => a.cosh(),
                    "tanh" => a.tanh(),
                    "exp" => a.exp(),
                    "log" => a.ln(),
                    "log2" => a.log2(),
                    "log10" => a.log10(),
                    "sqrt" => a.sqrt(),
                    "cbrt" => a.cbrt(),
                    "abs" => a.abs(),
                    "radians" => a.to_radians(),
                    "degrees" => a.to_degrees(),
                    "atan2" => a.atan2(b),
                    "min" => a.min(b),
                    "max" => a.max(b),
                    "hypot" => a.hypot(b),
                    "pow" => a.powf(b),
                    other => panic!("no reference for {other}"),
                };
                assert_eq!(want.to_bits(), reference.to_bits(), "{name}({a}, {b})");
                let text = match f.arity() {
                    1 => format!("{name}(x)"),
                    _ => format!("{name}(x, y)"),
                };
                let got = eval(&mut s, &text, [a, b], 0.0);
                assert_eq!(got.to_bits(), reference.to_bits(), "{text} at ({a}, {b})");
            }
        }
    }

    #[test]
    fn arithmetic_follows_precedence() {
        let mut s = scope_with(&[], &[]);
        let (x, y) = (1.7, -0.3);
        let cases: [(&str, f64); 8] = [
            ("x - y - 1", x - y - 1.0),
            ("x / y / 2", x / y / 2.0),
            ("-x^2", -(x * x)),
            ("2^3^2", 512.0),
            ("x * -y + 1", x * -y + 1.0),
            ("(x + y) * (x - y)", (x + y) * (x - y)),
            ("x^0.5", x.powf(0.5)),
            ("x^-2", x.powi(-2)),
        ];
        for (text, want) in cases {
            assert_eq!(eval(&mut s, text, [x, y], 0.0), want, "{text}");
        }
    }

    #[test]
    fn parameters_fold_and_intermediates_share() {
        let mut s = scope_with(
            &[("k", "2 * a"), ("a", "1.5")],
            &[("r", "sqrt(x^2 + y^2)"), ("r2", "r * r + k")],
        );
        let (r, uses) = s.resolve(&parse("r2 + u").unwrap(), 0).unwrap();
        assert!(uses.state && uses.input && !uses.mode);
        let p = Program::compile(&s, &[r]);
        let mut out = [0.0];
        p.run(&[3.0, 4.0], &[0.5], 0, &mut out);
        assert_eq!(out[0], 25.0 + 3.0 + 0.5);
        // The parameters are folded: no instruction computes 2 * 1.5.
        let (k, _) = s.resolve(&parse("k").unwrap(), 0).unwrap();
        assert_eq!(k, Resolved::Const(3.0));
        // r is computed once although r2 reads it twice.
        let sqrt_count = p
            .code
            .iter()
            .filter(|i| matches!(i, Inst::F1(Func::Sqrt, _)))
            .count();
        assert_eq!(sqrt_count, 1);
    }

    /// Products read once by a sum or difference are fused, every value stays the pair's
    /// bit for bit (one state at a time and in lanes), and a product read twice is not.
    #[test]
    fn fused_products_give_the_pairs_values() {
        let mut s = scope_with(&[], &[("p", "x * y")]);
        let cases: [(&str, fn(f64, f64, f64) -> f64, usize); 7] = [
            ("x * y + u", |x, y, u| x * y + u, 1),
            ("u + x * y", |x, y, u| u + x * y, 1),
            ("x * y - u", |x, y, u| x * y - u, 1),
            ("u - x * y", |x, y, u| u - x * y, 1),
            ("x^2 + u", |x, _, u| x * x + u, 1),
            ("u - y^2", |_, y, u| u - y * y, 1),
            // `p` is read twice: its product stays, one sum takes the other product.
            (
                "(p + u) * (p - u * y)",
                |x, y, u| (x * y + u) * (x * y - u * y),
                4,
            ),
        ];
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f64 / (1u64 << 53) as f64 * 4.0 - 2.0
        };
        for (text, f, instructions) in cases {
            let (r, _) = s.resolve(&parse(text).unwrap(), 0).unwrap();
            let p = Program::compile(&s, &[r]);
            assert_eq!(p.instructions(), instructions, "{text}: {:?}", p.code);
            let mut x = [[0.0; LANES]; 2];
            let mut u = [[0.0; LANES]; 1];
            for l in 0..LANES {
                x[0][l] = next();
                x[1][l] = next();
                u[0][l] = next();
            }
            let mut lanes = [[0.0; LANES]; 1];
            p.run_lanes(&x, &u, &[0; LANES], &mut lanes);
            for l in 0..LANES {
                let mut out = [0.0];
                p.run(&[x[0][l], x[1][l]], &[u[0][l]], 0, &mut out);
                let want = f(x[0][l], x[1][l], u[0][l]);
                assert_eq!(out[0].to_bits(), want.to_bits(), "{text}");
                assert_eq!(lanes[0][l].to_bits(), want.to_bits(), "{text}, lane {l}");
            }
        }
    }

    #[test]
    fn bad_expressions_are_named() {
        let mut s = scope_with(
            &[("zero", "0"), ("loop_a", "loop_b"), ("loop_b", "loop_a")],
            &[],
        );
        let mut err = |t: &str| s.resolve(&parse(t).unwrap(), 0).unwrap_err().message;
        assert!(err("x / zero").contains("division by zero: `zero` is 0"));
        assert!(err("foo + 1").contains("unknown name `foo`"));
        assert!(err("sin").contains("is a function"));
        assert!(err("sin(x, y)").contains("takes 1 argument, found 2"));
        assert!(err("frob(x)").contains("unknown function `frob`"));
        assert!(err("on(x)").contains("switching function"));
        assert!(err("loop_a").contains("defined in terms of itself: loop_a -> loop_b -> loop_a"));
        assert!(err("exp(1000)").contains("not finite"));
    }
}
