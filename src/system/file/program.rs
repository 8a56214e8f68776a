//! The compiled (register bytecode) form of a system file's expressions, from their
//! resolved trees ([`super::scope`]; the functions: [`super::func`]).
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

use super::expr::BinOp;
use super::func::*;
use super::scope::*;
use crate::system::{Lanes, Mode, LANES};

/// One instruction. The registers are `[states | inputs | constants | results]`: the
/// first three are copied in before the run, and instruction `i` writes result `i`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Inst {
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
    pub(super) dim: usize,
    pub(super) inputs: usize,
    pub(super) consts: Vec<f64>,
    /// `consts`, each on every lane.
    pub(super) const_lanes: Vec<Lanes>,
    /// Which program this is, for the per-thread lane registers (a clone is the same
    /// program: the same constants).
    pub(super) id: u64,
    pub(super) code: Vec<Inst>,
    pub(super) outputs: Vec<u32>,
}

/// Most registers of a program run on the fixed register array (a power of two).
pub(super) const SMALL: usize = 1024;

/// Lane register files kept per thread (a system's right-hand side, switches and energy,
/// and one more).
pub(super) const LANE_FILES: usize = 4;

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

    pub(super) fn registers(&self) -> usize {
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
    pub(super) fn run_small(
        &self,
        r: &mut [f64; SMALL],
        x: &[f64],
        u: &[f64],
        mode: Mode,
        out: &mut [f64],
    ) {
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
    pub(super) fn run_in(&self, r: &mut [f64], x: &[f64], u: &[f64], mode: Mode, out: &mut [f64]) {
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
    pub(super) fn run_lanes_in(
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

pub(super) const MASK: usize = SMALL - 1;

/// One instruction, its operands read through `at`.
#[inline(always)]
pub(super) fn eval(inst: Inst, at: impl Fn(u32) -> f64, mode: Mode) -> f64 {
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
    pub(super) fn operands_mut(&mut self) -> Vec<&mut u32> {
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
pub(super) fn fuse(mut code: Vec<Inst>, mut outputs: Vec<u32>, base: u32) -> (Vec<Inst>, Vec<u32>) {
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
pub(super) fn collect_consts(r: &Resolved, consts: &mut Vec<f64>, index: &mut HashMap<u64, u32>) {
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

pub(super) struct Compiler {
    pub(super) code: Vec<Inst>,
    /// Register of the first result.
    pub(super) base: u32,
    pub(super) dim: u32,
    pub(super) inputs: u32,
    pub(super) const_index: HashMap<u64, u32>,
    /// Mode bits already read.
    pub(super) memo: HashMap<usize, u32>,
    /// Intermediates already computed.
    pub(super) defs: HashMap<usize, u32>,
}

impl Compiler {
    pub(super) fn push(&mut self, inst: Inst) -> u32 {
        self.code.push(inst);
        self.base + (self.code.len() - 1) as u32
    }

    pub(super) fn emit(&mut self, r: &Resolved) -> u32 {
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
