//! Name resolution and constant folding: every expression of a file resolved once
//! against its names ([`Scope`]) into a [`Resolved`] tree, parameters and what is computed
//! from them alone folded to constants, intermediates kept as shared nodes.

use std::collections::HashMap;

use super::expr::{BinOp, Expr, Node, Span};
use super::func::*;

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
    pub(super) fn as_const(&self) -> Option<f64> {
        match self {
            Self::Const(v) => Some(*v),
            _ => None,
        }
    }
}

/// `a op b` on f64, as the bytecode computes it.
#[inline]
pub(super) fn bin(op: BinOp, a: f64, b: f64) -> f64 {
    match op {
        BinOp::Add => a + b,
        BinOp::Sub => a - b,
        BinOp::Mul => a * b,
        BinOp::Div => a / b,
        BinOp::Pow => a.powf(b),
    }
}

/// Integer powers up to this magnitude are `powi` (exact repeated products); others `powf`.
pub(super) const MAX_POWI: f64 = 64.0;

/// An error in one expression: which one (an index the caller gave), where in its text.
#[derive(Debug, Clone, PartialEq)]
pub struct ExprError {
    pub source: usize,
    pub offset: usize,
    pub message: String,
}

/// What a name stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Sym {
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
    pub(super) fn or(self, o: Uses) -> Uses {
        Uses {
            state: self.state || o.state,
            input: self.input || o.input,
            mode: self.mode || o.mode,
        }
    }
}

#[derive(Debug, Clone)]
pub(super) enum DefState {
    Todo,
    Active,
    Done(Resolved, Uses),
}

/// The names of a file and their resolved definitions.
#[derive(Debug, Clone)]
pub struct Scope {
    pub(super) n_states: usize,
    pub(super) n_inputs: usize,
    pub(super) names: HashMap<String, Sym>,
    pub(super) defs: Vec<Def>,
    pub(super) state: Vec<DefState>,
    /// Switch `i` is definition `switches[i]`.
    pub(super) switches: Vec<usize>,
    /// The definitions being resolved, innermost last (for cycle messages).
    pub(super) stack: Vec<usize>,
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
    pub(super) fn settle(&mut self, root: usize) -> Result<(), ExprError> {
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
    pub(super) fn dependencies(&self, i: usize) -> Vec<usize> {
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
    pub(super) fn finish(&mut self, i: usize) -> Result<(), ExprError> {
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
    pub(super) fn cycle(&self, i: usize) -> ExprError {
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

    pub(super) fn err(&self, source: usize, span: Span, message: String) -> ExprError {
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

    pub(super) fn call(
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

    pub(super) fn switch_names(&self) -> String {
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
pub(super) fn defines_in(r: &Resolved) -> Vec<usize> {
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
