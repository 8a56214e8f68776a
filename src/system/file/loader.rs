//! Reading a system file: the TOML format as written ([`Spec`]), and the [`Loader`] that checks it
//! table by table, resolves its names and compiles its expressions into a [`FileSystem`].

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use serde::Deserialize;
use toml::Spanned;

use super::func::Func;
use super::program::Program;
use super::scope::{self, Def, DefKind, ExprError, Resolved, Scope, Uses};
use super::{default_energy_band, expr, wgsl, FileSystem, DEFAULT_SUBSTEPS};
use crate::error::{Error, Result};
use crate::system::{
    mode_from_values, Interval, System, SystemOptions, MAX_SUBSTEPS, PROBE_POINTS,
};

/// Names a file may not give: WGSL's keywords and reserved words that could be mistaken
/// for names (generated code never uses a file's names, but a name that reads as a keyword
/// is refused so that the file reads the same in both), the functions and the language's
/// own names.
const RESERVED: &[&str] = &[
    "alias",
    "break",
    "case",
    "const",
    "const_assert",
    "continue",
    "continuing",
    "default",
    "diagnostic",
    "discard",
    "else",
    "enable",
    "false",
    "fn",
    "for",
    "if",
    "let",
    "loop",
    "override",
    "requires",
    "return",
    "struct",
    "switch",
    "true",
    "var",
    "while",
    "f16",
    "f32",
    "i32",
    "u32",
    "bool",
    "vec2",
    "vec3",
    "vec4",
    "mat2x2",
    "mat3x3",
    "mat4x4",
    "array",
    "atomic",
    "ptr",
    "sampler",
    "texture_2d",
    "private",
    "storage",
    "uniform",
    "workgroup",
    "function",
    "read",
    "write",
    "read_write",
    "self",
    "super",
    "null",
    "NULL",
    "this",
    "static",
    "typedef",
    "var",
    "void",
    "do",
    "mod",
    "mut",
    "new",
    "enum",
    "match",
    "type",
    "where",
    "yield",
    "async",
    "await",
    "export",
    "import",
    "module",
    "package",
    "public",
    "select",
    "bitcast",
    scope::ON,
    scope::PI,
];

/// A system file as written (spans are byte ranges in the file).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Spec {
    name: Option<Spanned<String>>,
    description: Option<String>,
    states: Spanned<Vec<Spanned<String>>>,
    #[serde(default)]
    inputs: Vec<Spanned<String>>,
    dt: Spanned<toml::Value>,
    substeps: Option<Spanned<i64>>,
    energy: Option<Spanned<String>>,
    h_max: Option<Spanned<toml::Value>>,
    energy_band: Option<Spanned<f64>>,
    #[serde(default)]
    switches: Vec<Spanned<String>>,
    equilibrium: Option<Spanned<Vec<Spanned<toml::Value>>>>,
    #[serde(default)]
    parameters: BTreeMap<Spanned<String>, Spanned<toml::Value>>,
    #[serde(default)]
    define: BTreeMap<Spanned<String>, Spanned<String>>,
    /// Absent: a data-only system (fitted from files, never integrated).
    rhs: Option<Spanned<BTreeMap<Spanned<String>, Spanned<String>>>>,
    #[serde(rename = "box")]
    bounds: Spanned<BTreeMap<Spanned<String>, Spanned<Vec<Spanned<toml::Value>>>>>,
    #[serde(default)]
    input_box: Option<Spanned<BTreeMap<Spanned<String>, Spanned<Vec<Spanned<toml::Value>>>>>>,
}

/// Where an expression's text sits in the file, for error positions.
#[derive(Debug, Clone)]
struct Source {
    label: String,
    /// Byte offset of the text's first character in the file (`None`: not from the file).
    at: Option<usize>,
}

/// A name that lives as long as the program: the [`System`] trait hands out `&'static`
/// names, so a file's names are interned once per distinct string (loading the same file
/// again reuses them).
fn intern(s: &str) -> &'static str {
    use std::sync::{Mutex, OnceLock};
    static NAMES: OnceLock<Mutex<HashSet<&'static str>>> = OnceLock::new();
    let mut set = NAMES
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some(&n) = set.get(s) {
        return n;
    }
    let n: &'static str = Box::leak(s.to_string().into_boxed_str());
    set.insert(n);
    n
}

fn intern_all(names: &[String]) -> &'static [&'static str] {
    let v: Vec<&'static str> = names.iter().map(|s| intern(s)).collect();
    // One slice per distinct list, interned by its joined form.
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    static LISTS: OnceLock<Mutex<HashMap<Vec<&'static str>, &'static [&'static str]>>> =
        OnceLock::new();
    let mut lists = LISTS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    if let Some(&l) = lists.get(&v) {
        return l;
    }
    let l: &'static [&'static str] = Box::leak(v.clone().into_boxed_slice());
    lists.insert(v, l);
    l
}

/// A file's text being read into a [`FileSystem`], with the sources of the expressions
/// read so far (for error positions).
pub(super) struct Loader<'a> {
    path: &'a Path,
    text: &'a str,
    sources: Vec<Source>,
}

/// 1-based line and column (in characters) of byte `offset` of `text`.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, before[start..].chars().count() + 1)
}

impl<'a> Loader<'a> {
    /// A loader of `text`, which `path` names in errors.
    pub(super) fn new(path: &'a Path, text: &'a str) -> Self {
        Self {
            path,
            text,
            sources: Vec::new(),
        }
    }

    fn error_at(&self, offset: Option<usize>, message: impl Into<String>) -> Error {
        let (line, column) = offset.map_or((0, 0), |o| line_col(self.text, o));
        Error::SystemFile {
            path: self.path.to_path_buf(),
            line,
            column,
            message: message.into(),
        }
    }

    fn error_span<T>(&self, s: &Spanned<T>, message: impl Into<String>) -> Error {
        self.error_at(Some(s.span().start), message)
    }

    fn expr_error(&self, e: ExprError) -> Error {
        let src = &self.sources[e.source];
        let message = format!("{}: {}", src.label, e.message);
        self.error_at(src.at.map(|a| a + e.offset), message)
    }

    /// Registers a string value as an expression source; returns its index and the file
    /// offset of its first character.
    fn source(&mut self, label: String, value: &Spanned<String>) -> usize {
        let start = value.span().start;
        // The span covers the quotes: skip `"`, `'`, `"""` or `'''` (and the newline a
        // multi-line string may start with).
        let rest = &self.text[start.min(self.text.len())..];
        let quote = if rest.starts_with("\"\"\"") || rest.starts_with("'''") {
            3 + usize::from(rest[3..].starts_with('\n'))
        } else if rest.starts_with('"') || rest.starts_with('\'') {
            1
        } else {
            0
        };
        let i = self.sources.len();
        self.sources.push(Source {
            label,
            at: Some(start + quote),
        });
        i
    }

    /// Parses a string value as an expression.
    fn parse_expr(
        &mut self,
        label: String,
        value: &Spanned<String>,
    ) -> Result<(expr::Expr, usize)> {
        let src = self.source(label, value);
        expr::parse(value.get_ref()).map(|e| (e, src)).map_err(|e| {
            self.expr_error(ExprError {
                source: src,
                offset: e.offset,
                message: e.message,
            })
        })
    }

    /// A number or an expression string, as an expression.
    fn value_expr(
        &mut self,
        label: String,
        v: &Spanned<toml::Value>,
    ) -> Result<(expr::Expr, usize)> {
        match v.get_ref() {
            toml::Value::String(s) => {
                let s = Spanned::new(v.span(), s.clone());
                self.parse_expr(label, &s)
            }
            toml::Value::Integer(i) => Ok(self.number(label, *i as f64, v)),
            toml::Value::Float(f) => {
                if !f.is_finite() {
                    return Err(self.error_span(v, format!("{label}: {f} is not finite")));
                }
                Ok(self.number(label, *f, v))
            }
            other => Err(self.error_span(
                v,
                format!(
                    "{label}: expected a number or an expression in quotes, found a {}",
                    other.type_str()
                ),
            )),
        }
    }

    fn number(
        &mut self,
        label: String,
        value: f64,
        v: &Spanned<toml::Value>,
    ) -> (expr::Expr, usize) {
        let i = self.sources.len();
        self.sources.push(Source {
            label,
            at: Some(v.span().start),
        });
        let len = v.span().end - v.span().start;
        (
            expr::Expr {
                node: expr::Node::Num(value),
                span: (0, len),
            },
            i,
        )
    }

    fn check_name(
        &self,
        what: &str,
        n: &Spanned<String>,
        seen: &mut HashSet<String>,
    ) -> Result<()> {
        let s = n.get_ref();
        let ident = s
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ident {
            return Err(self.error_span(
                n,
                format!("{what} `{s}` is not a name (letters, digits and `_`, not starting with a digit)"),
            ));
        }
        if Func::from_name(s).is_some() {
            return Err(self.error_span(n, format!("{what} `{s}` is named like a function")));
        }
        if RESERVED.contains(&s.as_str()) {
            return Err(self.error_span(
                n,
                format!("{what} `{s}` is a reserved word (of WGSL or of system files)"),
            ));
        }
        if !seen.insert(s.clone()) {
            return Err(self.error_span(n, format!("`{s}` is defined twice")));
        }
        Ok(())
    }

    /// The switching functions: the `[define]` intermediates `switches` names, in
    /// mode-bit order.
    fn switch_defs(&self, spec: &Spec, scope: &Scope) -> Result<Vec<usize>> {
        if spec.switches.len() > 31 {
            return Err(self.error_span(&spec.switches[31], "at most 31 switching functions"));
        }
        let mut switch_defs = Vec::new();
        for s in &spec.switches {
            let Some(d) = scope.def_index(s.get_ref()) else {
                return Err(self.error_span(
                    s,
                    format!(
                        "switch `{}` is not an intermediate of [define]",
                        s.get_ref()
                    ),
                ));
            };
            if scope.defs()[d].kind != DefKind::Intermediate {
                return Err(self.error_span(
                    s,
                    format!(
                        "switch `{}` is a parameter (a constant, never crossing zero): a switching function is an intermediate of [define]",
                        s.get_ref()
                    ),
                ));
            }
            if switch_defs.contains(&d) {
                return Err(self.error_span(s, format!("switch `{}` is listed twice", s.get_ref())));
            }
            switch_defs.push(d);
        }
        Ok(switch_defs)
    }

    /// The file's `equilibrium`: one constant per state, inside the box.
    fn equilibrium(
        &mut self,
        spec: &Spec,
        scope: &mut Scope,
        bounds: &[Interval],
        states: &[String],
    ) -> Result<Option<Vec<f64>>> {
        Ok(match &spec.equilibrium {
            None => None,
            Some(eq) => {
                if eq.get_ref().len() != states.len() {
                    return Err(self.error_span(
                        eq,
                        format!(
                            "equilibrium has {} values for {} states",
                            eq.get_ref().len(),
                            states.len()
                        ),
                    ));
                }
                let mut v = Vec::new();
                for (i, c) in eq.get_ref().iter().enumerate() {
                    let (e, s) = self.value_expr(format!("equilibrium[{i}]"), c)?;
                    let value = scope
                        .constant(&e, s, "equilibrium")
                        .map_err(|e| self.expr_error(e))?;
                    let b = bounds[i];
                    if !(b.lo <= value && value <= b.hi) {
                        return Err(self.error_span(
                            c,
                            format!(
                                "equilibrium[{i}]: {} = {value} is outside the box [{}, {}]",
                                states[i], b.lo, b.hi
                            ),
                        ));
                    }
                    v.push(value);
                }
                Some(v)
            }
        })
    }

    /// The file as a system: one step per part of the format, in dependency order (names,
    /// definitions, the constants, the boxes, the functions), then the generated WGSL.
    pub(super) fn load(mut self, options: SystemOptions) -> Result<FileSystem> {
        let spec: Spec = toml::from_str(self.text).map_err(|e| {
            let at = e.span().map(|s| s.start);
            self.error_at(at, e.message().trim().to_string())
        })?;
        let (states, inputs) = self.names(&spec)?;
        let mut scope = self.definitions(&spec, options, &states, &inputs)?;
        let switch_defs = self.switch_defs(&spec, &scope)?;
        scope.set_switches(switch_defs.clone());
        let parameters = self.parameters(&mut scope)?;
        let (dt, substeps) = self.time_step(&spec, options, &mut scope)?;
        let h_max = self.energy_bound(&spec, &mut scope)?;
        let bounds = self.boxes("box", &spec.bounds, &states, &mut scope)?;
        let input_bounds = self.input_box(&spec, options, &inputs, &mut scope)?;
        let equilibrium = self.equilibrium(&spec, &mut scope, &bounds, &states)?;
        let (energy, switches, rhs) = self.functions(&spec, &mut scope, &switch_defs, &states)?;

        let name = self.display_name(&spec);
        let wgsl = match &spec.rhs {
            None => Err("it has no right-hand side (a data-only system)".to_string()),
            Some(_) => wgsl::generate(
                &mut scope,
                &wgsl::Piece {
                    name: &name,
                    states: &states,
                    inputs: inputs.len(),
                    energy: energy.as_ref(),
                    switches: &switches,
                    rhs: &rhs,
                },
            )
            .map_err(|e| e.0),
        };
        let sys = FileSystem {
            path: self.path.to_path_buf(),
            name: intern(&name),
            description: spec.description.clone(),
            states: intern_all(&states),
            inputs: intern_all(&inputs),
            dt,
            substeps,
            bounds,
            input_bounds,
            h_max: h_max.unwrap_or(0.0),
            energy: energy
                .as_ref()
                .map(|e| Program::compile(&scope, std::slice::from_ref(e))),
            switches: Program::compile(&scope, &switches),
            rhs: Program::compile(&scope, &rhs),
            zero_input: vec![0.0; inputs.len()],
            equilibrium,
            parameters,
            wgsl,
            energy_band: 0.0,
        };
        self.finish(sys, &mut scope, &spec, &states)
    }

    /// The names of the states and inputs, every name of the file checked: a name, not a
    /// function's or a reserved word, defined once, no clash with the output columns.
    fn names(&self, spec: &Spec) -> Result<(Vec<String>, Vec<String>)> {
        let mut seen = HashSet::new();
        if spec.states.get_ref().is_empty() {
            return Err(self.error_span(&spec.states, "`states` is empty"));
        }
        for s in spec.states.get_ref() {
            self.check_name("state", s, &mut seen)?;
        }
        for s in &spec.inputs {
            self.check_name("input", s, &mut seen)?;
        }
        for k in spec.parameters.keys() {
            self.check_name("parameter", k, &mut seen)?;
        }
        for k in spec.define.keys() {
            self.check_name("intermediate", k, &mut seen)?;
        }
        let states: Vec<String> = spec
            .states
            .get_ref()
            .iter()
            .map(|s| s.get_ref().clone())
            .collect();
        let inputs: Vec<String> = spec.inputs.iter().map(|s| s.get_ref().clone()).collect();
        let state_refs: Vec<&str> = states.iter().map(String::as_str).collect();
        for n in spec.states.get_ref().iter().chain(&spec.inputs) {
            if let Some(why) = crate::system::column_clash(n.get_ref(), &state_refs) {
                return Err(self.error_span(n, format!("{why}: rename it")));
            }
        }
        Ok((states, inputs))
    }

    /// The scope of the file's definitions: `[parameters]` (with the `--damping`
    /// override) and `[define]`'s intermediates.
    fn definitions(
        &mut self,
        spec: &Spec,
        options: SystemOptions,
        states: &[String],
        inputs: &[String],
    ) -> Result<Scope> {
        let mut defs = Vec::new();
        let mut damping_found = false;
        for (k, v) in &spec.parameters {
            let label = format!("parameters.{}", k.get_ref());
            let (expr, source) = match options.damping {
                Some(d) if k.get_ref() == "damping" => {
                    damping_found = true;
                    crate::system::check_damping(d)?;
                    let i = self.sources.len();
                    self.sources.push(Source {
                        label: "--damping".into(),
                        at: None,
                    });
                    (
                        expr::Expr {
                            node: expr::Node::Num(d),
                            span: (0, 0),
                        },
                        i,
                    )
                }
                _ => self.value_expr(label, v)?,
            };
            defs.push(Def {
                name: k.get_ref().clone(),
                kind: DefKind::Parameter,
                expr,
                source,
            });
        }
        if let (Some(d), false) = (options.damping, damping_found) {
            return Err(Error::invalid(
                "damping",
                d,
                "no override: the system file has no parameter named `damping`",
            ));
        }
        for (k, v) in &spec.define {
            let (expr, source) = self.parse_expr(format!("define.{}", k.get_ref()), v)?;
            defs.push(Def {
                name: k.get_ref().clone(),
                kind: DefKind::Intermediate,
                expr,
                source,
            });
        }
        Ok(Scope::new(states, inputs, defs))
    }

    /// Every parameter's value (each must be constant: resolving reports the first that is
    /// not), in the file's order.
    fn parameters(&self, scope: &mut Scope) -> Result<Vec<(String, f64)>> {
        for i in 0..scope.defs().len() {
            if scope.defs()[i].kind == DefKind::Parameter {
                scope.def(i).map_err(|e| self.expr_error(e))?;
            }
        }
        Ok((0..scope.defs().len())
            .filter(|&i| scope.defs()[i].kind == DefKind::Parameter)
            .map(|i| {
                let v = match scope.resolved_def(i) {
                    Some(Resolved::Const(v)) => *v,
                    _ => f64::NAN,
                };
                (scope.defs()[i].name.clone(), v)
            })
            .collect())
    }

    /// `dt` (or the `--dt` override) and `substeps`.
    fn time_step(
        &mut self,
        spec: &Spec,
        options: SystemOptions,
        scope: &mut Scope,
    ) -> Result<(f64, usize)> {
        let dt = match options.dt {
            Some(dt) => dt,
            None => {
                let (e, s) = self.value_expr("dt".into(), &spec.dt)?;
                scope
                    .constant(&e, s, "dt")
                    .map_err(|e| self.expr_error(e))?
            }
        };
        if !(dt.is_finite() && dt > 0.0) {
            return Err(self.error_span(&spec.dt, format!("dt: {dt} is not a finite number > 0")));
        }
        let substeps = match &spec.substeps {
            Some(n) if *n.get_ref() >= 1 && *n.get_ref() <= MAX_SUBSTEPS as i64 => {
                *n.get_ref() as usize
            }
            Some(n) => {
                return Err(self.error_span(
                    n,
                    format!("substeps: {} is not in 1..={}", n.get_ref(), MAX_SUBSTEPS),
                ))
            }
            None => DEFAULT_SUBSTEPS,
        };
        Ok((dt, substeps))
    }

    /// `h_max`, given with `energy` or not at all, and then a constant the box and the
    /// equilibrium may use.
    fn energy_bound(&mut self, spec: &Spec, scope: &mut Scope) -> Result<Option<f64>> {
        let h_max = match (&spec.energy, &spec.h_max) {
            (Some(_), Some(h)) => {
                let (e, s) = self.value_expr("h_max".into(), h)?;
                let v = scope
                    .constant(&e, s, "h_max")
                    .map_err(|e| self.expr_error(e))?;
                Some(v)
            }
            (None, None) => None,
            (Some(e), None) => {
                return Err(self.error_span(e, "`energy` is given without `h_max`"));
            }
            (None, Some(h)) => {
                return Err(self.error_span(h, "`h_max` is given without `energy`"));
            }
        };
        if let (Some(h), Some(at)) = (h_max, &spec.h_max) {
            let src = self.sources.len() - 1;
            if !scope.add_constant("h_max", h, src) {
                return Err(self.error_span(
                    at,
                    "a parameter is named `h_max`, the name of the file's energy bound: rename it",
                ));
            }
        }
        Ok(h_max)
    }

    /// The `[input_box]` (required with inputs), or `±u_max` for every input with the
    /// `--u-max` override.
    fn input_box(
        &mut self,
        spec: &Spec,
        options: SystemOptions,
        inputs: &[String],
        scope: &mut Scope,
    ) -> Result<Vec<Interval>> {
        let given = match (&spec.input_box, inputs.is_empty()) {
            (Some(b), _) => self.boxes("input_box", b, inputs, scope)?,
            (None, true) => Vec::new(),
            (None, false) => {
                return Err(self.error_span(
                    &spec.inputs[0],
                    "inputs are declared without an [input_box]",
                ));
            }
        };
        match options.u_max {
            None => Ok(given),
            Some(_) if inputs.is_empty() => Err(Error::NoInputs {
                system: self.display_name(spec),
            }),
            Some(u) => {
                crate::system::check_u_max(u)?;
                Ok(vec![Interval::new(-u, u); inputs.len()])
            }
        }
    }

    /// The three functions, resolved: the energy (of the state only), the switching
    /// functions (which may not read the mode) and the right-hand side.
    #[allow(clippy::type_complexity)]
    fn functions(
        &mut self,
        spec: &Spec,
        scope: &mut Scope,
        switch_defs: &[usize],
        states: &[String],
    ) -> Result<(Option<Resolved>, Vec<Resolved>, Vec<Resolved>)> {
        let energy = match &spec.energy {
            None => None,
            Some(e) => {
                let (expr, s) = self.parse_expr("energy".into(), e)?;
                let (r, uses) = scope.resolve(&expr, s).map_err(|e| self.expr_error(e))?;
                self.only_state("energy", e, uses)?;
                Some(r)
            }
        };
        let mut switches = Vec::new();
        for (i, &d) in switch_defs.iter().enumerate() {
            let (r, uses) = scope.def(d).map_err(|e| self.expr_error(e))?;
            if uses.mode {
                return Err(self.error_span(
                    &spec.switches[i],
                    format!(
                        "switch `{}` reads the mode (`on`): only a right-hand side may",
                        spec.switches[i].get_ref()
                    ),
                ));
            }
            switches.push(r);
        }
        let mut rhs = Vec::new();
        if let Some(rhs_spec) = &spec.rhs {
            self.right_hand_sides(rhs_spec, states, scope, &mut rhs)?;
        }
        Ok((energy, switches, rhs))
    }

    /// The right-hand side of every state, resolved, into `rhs` (in the states' order).
    fn right_hand_sides(
        &mut self,
        rhs_spec: &Spanned<BTreeMap<Spanned<String>, Spanned<String>>>,
        states: &[String],
        scope: &mut Scope,
        rhs: &mut Vec<Resolved>,
    ) -> Result<()> {
        let rhs_table = rhs_spec.get_ref();
        for k in rhs_table.keys() {
            if !states.contains(k.get_ref()) {
                return Err(self.error_span(
                    k,
                    format!(
                        "[rhs] has `{}`, which is not a state (states: {})",
                        k.get_ref(),
                        states.join(", ")
                    ),
                ));
            }
        }
        for s in states {
            let Some((_, v)) = rhs_table.iter().find(|(k, _)| k.get_ref() == s) else {
                return Err(self.error_span(
                    rhs_spec,
                    format!(
                        "[rhs] has {} right-hand sides for {} states: none for `{s}`",
                        rhs_table.len(),
                        states.len()
                    ),
                ));
            };
            let (expr, src) = self.parse_expr(format!("rhs.{s}"), v)?;
            let (r, _) = scope.resolve(&expr, src).map_err(|e| self.expr_error(e))?;
            rhs.push(r);
        }
        Ok(())
    }

    /// The energy band (given or measured) and the probe of every expression.
    fn finish(
        &self,
        sys: FileSystem,
        scope: &mut Scope,
        spec: &Spec,
        states: &[String],
    ) -> Result<FileSystem> {
        let band = match &spec.energy_band {
            Some(b) if b.get_ref().is_finite() && *b.get_ref() > 0.0 => *b.get_ref(),
            Some(b) => {
                return Err(self.error_span(
                    b,
                    format!("energy_band: {} is not a finite number > 0", b.get_ref()),
                ));
            }
            None => default_energy_band(&sys),
        };
        let sys = FileSystem {
            energy_band: band,
            ..sys
        };
        self.probe(&sys, scope, spec, states)?;
        Ok(sys)
    }

    fn display_name(&self, spec: &Spec) -> String {
        match &spec.name {
            Some(n) => n.get_ref().clone(),
            None => self
                .path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "system".into()),
        }
    }

    /// The energy is a function of the state: it may not read the mode, and reads every
    /// input as 0 (the autonomous system's region).
    fn only_state(&self, what: &str, at: &Spanned<String>, uses: Uses) -> Result<()> {
        if uses.mode {
            return Err(self.error_span(
                at,
                format!("{what} reads the mode (`on`): only a right-hand side may"),
            ));
        }
        Ok(())
    }

    /// One `[lo, hi]` per name, constant, finite, `lo < hi`.
    #[allow(clippy::type_complexity)]
    fn boxes(
        &mut self,
        table: &str,
        b: &Spanned<BTreeMap<Spanned<String>, Spanned<Vec<Spanned<toml::Value>>>>>,
        names: &[String],
        scope: &mut Scope,
    ) -> Result<Vec<Interval>> {
        for k in b.get_ref().keys() {
            if !names.contains(k.get_ref()) {
                return Err(self.error_span(
                    k,
                    format!(
                        "[{table}] has `{}`, which is not one of {}",
                        k.get_ref(),
                        names.join(", ")
                    ),
                ));
            }
        }
        let mut out = Vec::new();
        for n in names {
            let Some((_, v)) = b.get_ref().iter().find(|(k, _)| k.get_ref() == n) else {
                return Err(self.error_span(b, format!("[{table}] has no interval for `{n}`")));
            };
            let [lo, hi] = v.get_ref().as_slice() else {
                return Err(self.error_span(v, format!("{table}.{n}: expected [lo, hi]")));
            };
            let (le, ls) = self.value_expr(format!("{table}.{n}[0]"), lo)?;
            let lo_v = scope
                .constant(&le, ls, "a bound")
                .map_err(|e| self.expr_error(e))?;
            let (he, hs) = self.value_expr(format!("{table}.{n}[1]"), hi)?;
            let hi_v = scope
                .constant(&he, hs, "a bound")
                .map_err(|e| self.expr_error(e))?;
            if !(lo_v < hi_v) {
                return Err(self.error_span(
                    v,
                    format!("{table}.{n}: [{lo_v}, {hi_v}] is empty or inverted (needs lo < hi)"),
                ));
            }
            if !(hi_v - lo_v).is_finite() {
                return Err(self.error_span(
                    v,
                    format!(
                        "{table}.{n}: [{lo_v:e}, {hi_v:e}] is wider than a double holds (hi - lo overflows)"
                    ),
                ));
            }
            let limit = crate::system::MAX_INPUT_BOUND;
            if table == "input_box" && (lo_v.abs() > limit || hi_v.abs() > limit) {
                return Err(self.error_span(
                    v,
                    format!("{table}.{n}: [{lo_v}, {hi_v}] reaches past ±{limit:e}"),
                ));
            }
            out.push(Interval::new(lo_v, hi_v));
        }
        Ok(out)
    }

    /// Evaluates every intermediate, the energy, the switches and the right-hand side at
    /// Halton points of the region (with inputs at Halton points of the input box, and
    /// zero), so that an expression that is not finite there is named before any work.
    fn probe(
        &self,
        sys: &FileSystem,
        scope: &mut Scope,
        spec: &Spec,
        states: &[String],
    ) -> Result<()> {
        let d = states.len();
        let p = sys.input_dim();
        // Roots: every intermediate that is not constant, then the three functions.
        let mut roots = Vec::new();
        let mut labels: Vec<(String, Option<usize>)> = Vec::new();
        for i in 0..scope.defs().len() {
            if scope.defs()[i].kind == DefKind::Intermediate {
                if let Some(r) = scope.resolved_def(i) {
                    if !matches!(r, Resolved::Const(_)) {
                        roots.push(Resolved::Define(i));
                        let src = scope.defs()[i].source;
                        labels.push((
                            format!("define.{}", scope.defs()[i].name),
                            self.sources[src].at,
                        ));
                    }
                }
            }
        }
        let probe = Program::compile(scope, &roots);
        let halton = crate::sampling::qmc::Halton::new(d + p)?;
        let mut point = vec![0.0; d + p];
        let mut vals = vec![0.0; probe.len()];
        let mut dx = vec![0.0; d];
        let mut sw = vec![0.0; sys.n_switches()];
        let mut checked = 0;
        for index in 0..PROBE_POINTS {
            halton.point(index, &mut point)?;
            let mut x: Vec<f64> = (0..d)
                .map(|c| sys.bounds[c].lo + sys.bounds[c].width() * point[c])
                .collect();
            if index == 0 {
                // The box's centre too.
                x = sys.bounds.iter().map(|b| 0.5 * (b.lo + b.hi)).collect();
            }
            let h = sys.energy(&x);
            if !h.is_finite() {
                return Err(self.at_state(
                    spec.energy.as_ref().map(|e| e.span().start),
                    "energy",
                    &x,
                    states,
                    h,
                ));
            }
            if h > sys.h_max() {
                continue;
            }
            checked += 1;
            let u: Vec<f64> = (0..p)
                .map(|c| {
                    let b = sys.input_bounds[c];
                    b.lo + b.width() * point[d + c]
                })
                .collect();
            for input in [&sys.zero_input, &u] {
                sys.switches.run(&x, input, 0, &mut sw);
                let mode = mode_from_values(&sw);
                probe.run(&x, input, mode, &mut vals);
                if let Some(k) = vals.iter().position(|v| !v.is_finite()) {
                    let (label, at) = &labels[k];
                    return Err(self.at_state_input(*at, label, &x, input, states, vals[k]));
                }
                for (k, s) in sw.iter().enumerate() {
                    if !s.is_finite() {
                        return Err(self.at_state_input(
                            Some(spec.switches[k].span().start),
                            &format!("switch {}", spec.switches[k].get_ref()),
                            &x,
                            input,
                            states,
                            *s,
                        ));
                    }
                }
                sys.rhs.run(&x, input, mode, &mut dx);
                if let Some(k) = dx.iter().position(|v| !v.is_finite()) {
                    let name = &states[k];
                    let at = spec.rhs.as_ref().and_then(|r| {
                        r.get_ref()
                            .iter()
                            .find(|(key, _)| key.get_ref() == name)
                            .map(|(_, v)| v.span().start)
                    });
                    return Err(self.at_state_input(
                        at,
                        &format!("rhs.{name}"),
                        &x,
                        input,
                        states,
                        dx[k],
                    ));
                }
            }
        }
        if checked == 0 {
            return Err(self.error_at(
                spec.h_max.as_ref().map(|h| h.span().start),
                format!(
                    "no state of the box has energy <= h_max ({}): the region is empty",
                    sys.h_max()
                ),
            ));
        }
        Ok(())
    }

    fn at_state(
        &self,
        at: Option<usize>,
        label: &str,
        x: &[f64],
        names: &[String],
        v: f64,
    ) -> Error {
        self.error_at(
            at,
            format!(
                "{label} is {v} at the sampled state {}",
                show_state(names, x)
            ),
        )
    }

    fn at_state_input(
        &self,
        at: Option<usize>,
        label: &str,
        x: &[f64],
        u: &[f64],
        names: &[String],
        v: f64,
    ) -> Error {
        let inputs = if u.iter().all(|&v| v == 0.0) {
            String::new()
        } else {
            format!(" with inputs {u:?}")
        };
        self.error_at(
            at,
            format!(
                "{label} is {v} at the sampled state {}{inputs}",
                show_state(names, x)
            ),
        )
    }
}

fn show_state(names: &[String], x: &[f64]) -> String {
    let parts: Vec<String> = names
        .iter()
        .zip(x)
        .map(|(n, v)| format!("{n} = {v}"))
        .collect();
    format!("({})", parts.join(", "))
}
