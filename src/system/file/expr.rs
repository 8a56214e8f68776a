//! The expression language of system files: parsing into an operator tree with spans.
//!
//! `+ - * / ^`, unary minus, parentheses, numbers (`1`, `0.5`, `1e-3`), names and calls
//! `f(a, b)`. Precedence, lowest first: `+ -` (left), `* /` (left), unary `-`, `^` (right),
//! so `-x^2 = -(x^2)`, `2^3^2 = 2^9` and `a - b - c = (a - b) - c`, as in mathematics and
//! in Python (`**`). The grammar is `expr.pest`; [`build`] applies the precedence.

use pest::iterators::Pairs;
use pest::Parser;

/// Byte range of a node in the expression's text.
pub type Span = (usize, usize);

/// A binary operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
}

impl BinOp {
    /// The operator's symbol, as written in files and in WGSL (`^` has no WGSL form).
    pub fn symbol(self) -> &'static str {
        match self {
            Self::Add => "+",
            Self::Sub => "-",
            Self::Mul => "*",
            Self::Div => "/",
            Self::Pow => "^",
        }
    }
}

/// A node of the operator tree.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    Num(f64),
    Name(String),
    Neg(Box<Expr>),
    Bin(BinOp, Box<Expr>, Box<Expr>),
    Call(String, Vec<Expr>),
}

/// A node with the span of text it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Expr {
    pub node: Node,
    pub span: Span,
}

impl BinOp {
    /// Binding strength: `+ -` 1, `* /` 2, `^` 4 (unary minus is 3).
    fn precedence(self) -> u8 {
        match self {
            Self::Add | Self::Sub => 1,
            Self::Mul | Self::Div => 2,
            Self::Pow => 4,
        }
    }
}

impl Expr {
    fn precedence(&self) -> u8 {
        match &self.node {
            Node::Bin(op, ..) => op.precedence(),
            Node::Neg(_) => 3,
            _ => 5,
        }
    }
}

impl Expr {
    /// The expression written back for a message, its first 60 characters when longer (a
    /// subtree can hold [`MAX_NODES`] nodes).
    pub fn brief(&self) -> String {
        crate::error::brief(&self.to_string(), 60)
    }
}

/// The expression written back with the parentheses its tree needs (for messages).
impl std::fmt::Display for Expr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let wrap = |e: &Expr, min: u8, f: &mut std::fmt::Formatter<'_>| {
            if e.precedence() < min {
                write!(f, "({e})")
            } else {
                write!(f, "{e}")
            }
        };
        match &self.node {
            Node::Num(v) => write!(f, "{v}"),
            Node::Name(n) => f.write_str(n),
            Node::Neg(a) => {
                f.write_str("-")?;
                wrap(a, 3, f)
            }
            Node::Bin(op, a, b) => {
                let p = op.precedence();
                // Left-associative operators need parentheses on an equal right operand,
                // `^` (right-associative) on an equal left one.
                let (pa, pb) = if *op == BinOp::Pow {
                    (p + 1, p)
                } else {
                    (p, p + 1)
                };
                wrap(a, pa, f)?;
                write!(f, " {} ", op.symbol())?;
                wrap(b, pb, f)
            }
            Node::Call(name, args) => {
                write!(f, "{name}(")?;
                for (i, a) in args.iter().enumerate() {
                    if i > 0 {
                        f.write_str(", ")?;
                    }
                    write!(f, "{a}")?;
                }
                f.write_str(")")
            }
        }
    }
}

/// A syntax error at a byte offset of the expression.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntaxError {
    pub offset: usize,
    pub message: String,
}

#[derive(pest_derive::Parser)]
#[grammar = "system/file/expr.pest"]
struct Grammar;

/// The deepest expression tree a system file may hold, and the deepest nesting of
/// parentheses and calls. The later passes (resolving, the bytecode, the WGSL piece,
/// messages, dropping the tree) recurse over one expression's tree, so this depth bounds
/// their stack; a test runs every pass at it on a thread of 2 MiB (the test harness's). A
/// longer sum is split with `[define]` intermediates, which the passes take one at a time.
pub const MAX_DEPTH: usize = 1000;

/// The most nodes (numbers, names, operators, calls) one expression may have: about a
/// megabyte of text at the densest (`x+x+...`), and some 20 MB of tree.
pub const MAX_NODES: usize = 200_000;

/// Parses one expression.
pub fn parse(text: &str) -> Result<Expr, SyntaxError> {
    check_nesting(text)?;
    let mut pairs = Grammar::parse(Rule::formula, text).map_err(|e| {
        let offset = match e.location {
            pest::error::InputLocation::Pos(p) => p,
            pest::error::InputLocation::Span((s, _)) => s,
        };
        SyntaxError {
            offset,
            message: describe(&e.variant, text, offset),
        }
    })?;
    let expr = pairs.next().expect("formula holds one expr");
    let mut nodes = 0;
    build(expr.into_inner(), &mut nodes).map(|(e, _)| e)
}

/// Refuses parentheses (and calls) nested deeper than [`MAX_DEPTH`] before the grammar,
/// whose rules recurse once per level, sees them.
fn check_nesting(text: &str) -> Result<(), SyntaxError> {
    let mut depth = 0usize;
    for (i, b) in text.bytes().enumerate() {
        match b {
            b'(' => {
                depth += 1;
                if depth > MAX_DEPTH {
                    return Err(SyntaxError {
                        offset: i,
                        message: format!(
                            "parentheses and calls nest more than {MAX_DEPTH} deep here (the limit)"
                        ),
                    });
                }
            }
            b')' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
}

/// A short message for a pest error: what was expected where.
fn describe(variant: &pest::error::ErrorVariant<Rule>, text: &str, offset: usize) -> String {
    let found = match text[offset..].chars().next() {
        Some(c) => format!("`{c}`"),
        None => "the end of the expression".to_string(),
    };
    match variant {
        pest::error::ErrorVariant::ParsingError { positives, .. } => {
            let mut wanted: Vec<&str> = positives
                .iter()
                .map(|r| match r {
                    Rule::number | Rule::call | Rule::ident | Rule::neg | Rule::expr => {
                        "a number, a name or `(`"
                    }
                    Rule::add | Rule::sub | Rule::mul | Rule::div | Rule::pow => "an operator",
                    Rule::EOI => "the end of the expression",
                    _ => "an expression",
                })
                .collect();
            wanted.sort();
            wanted.dedup();
            if wanted.is_empty() {
                format!("unexpected {found}")
            } else {
                format!("expected {}, found {found}", wanted.join(" or "))
            }
        }
        pest::error::ErrorVariant::CustomError { message } => message.clone(),
    }
}

fn span_of(pair: &pest::iterators::Pair<Rule>) -> Span {
    let s = pair.as_span();
    (s.start(), s.end())
}

/// An operator waiting on the stack of [`build`]: unary minus or a binary operator, with
/// the offset of its symbol.
#[derive(Clone, Copy)]
enum Pending {
    Neg(usize),
    Bin(BinOp, usize),
}

impl Pending {
    /// Whether this operator, on the stack, applies before the binary `next` is pushed:
    /// it binds tighter, or as tight and `next` is left-associative.
    fn applies_before(self, next: BinOp) -> bool {
        let p = match self {
            Self::Neg(_) => 3,
            Self::Bin(op, _) => op.precedence(),
        };
        let q = next.precedence();
        p > q || (p == q && next != BinOp::Pow)
    }
}

/// The tree of one `expr` (operands and operators in a row), with its depth.
///
/// Precedence by two stacks (Dijkstra's shunting yard), not recursion, so `- - ... x` or
/// `x ^ x ^ ... x` costs no stack; only parentheses and calls recurse, and
/// [`check_nesting`] bounds them. Each node's depth is checked against [`MAX_DEPTH`] as
/// it is made, and the count of nodes against [`MAX_NODES`].
fn build(pairs: Pairs<Rule>, nodes: &mut usize) -> Result<(Expr, usize), SyntaxError> {
    let mut operands: Vec<(Expr, usize)> = Vec::new();
    let mut pending: Vec<Pending> = Vec::new();
    for p in pairs {
        let at = p.as_span().start();
        let op = match p.as_rule() {
            Rule::neg => {
                pending.push(Pending::Neg(at));
                continue;
            }
            Rule::add => BinOp::Add,
            Rule::sub => BinOp::Sub,
            Rule::mul => BinOp::Mul,
            Rule::div => BinOp::Div,
            Rule::pow => BinOp::Pow,
            _ => {
                operands.push(primary(p, nodes)?);
                continue;
            }
        };
        while let Some(&top) = pending.last() {
            if !top.applies_before(op) {
                break;
            }
            pending.pop();
            apply(top, &mut operands, nodes)?;
        }
        pending.push(Pending::Bin(op, at));
    }
    while let Some(top) = pending.pop() {
        apply(top, &mut operands, nodes)?;
    }
    let out = operands.pop().expect("an expr holds an operand");
    debug_assert!(operands.is_empty(), "every operator took its operands");
    Ok(out)
}

/// Counts a new node of depth `depth`, made at `offset`, against the limits.
fn count(nodes: &mut usize, depth: usize, offset: usize) -> Result<(), SyntaxError> {
    *nodes += 1;
    let message = if *nodes > MAX_NODES {
        format!("the expression has more than {MAX_NODES} terms and operations (the limit)")
    } else if depth > MAX_DEPTH {
        format!("the expression nests more than {MAX_DEPTH} operations deep here (the limit)")
    } else {
        return Ok(());
    };
    Err(SyntaxError {
        offset,
        message: format!("{message}: split it with [define] intermediates"),
    })
}

/// Applies a pending operator to the operands on top of the stack.
fn apply(
    op: Pending,
    operands: &mut Vec<(Expr, usize)>,
    nodes: &mut usize,
) -> Result<(), SyntaxError> {
    let (b, db) = operands.pop().expect("an operator has an operand after it");
    let (node, span, depth) = match op {
        Pending::Neg(at) => {
            let span = (at, b.span.1);
            (Node::Neg(Box::new(b)), span, db + 1)
        }
        Pending::Bin(op, _) => {
            let (a, da) = operands
                .pop()
                .expect("a binary operator has an operand before it");
            let span = (a.span.0, b.span.1);
            (
                Node::Bin(op, Box::new(a), Box::new(b)),
                span,
                da.max(db) + 1,
            )
        }
    };
    let at = match op {
        Pending::Neg(at) | Pending::Bin(_, at) => at,
    };
    count(nodes, depth, at)?;
    operands.push((Expr { node, span }, depth));
    Ok(())
}

/// A number, a name, a call or a parenthesised expression, with its depth.
fn primary(
    p: pest::iterators::Pair<Rule>,
    nodes: &mut usize,
) -> Result<(Expr, usize), SyntaxError> {
    let span = span_of(&p);
    let (node, depth) = match p.as_rule() {
        Rule::number => {
            let v: f64 = p.as_str().parse().map_err(|_| SyntaxError {
                offset: span.0,
                message: format!("`{}` is not a number", p.as_str()),
            })?;
            if !v.is_finite() {
                return Err(SyntaxError {
                    offset: span.0,
                    message: format!("`{}` is too large for a double", p.as_str()),
                });
            }
            (Node::Num(v), 1)
        }
        Rule::ident => (Node::Name(p.as_str().to_string()), 1),
        Rule::call => {
            let mut inner = p.into_inner();
            let name = inner.next().expect("a call starts with its name");
            let mut args = Vec::new();
            let mut depth = 0;
            for a in inner {
                let (e, d) = build(a.into_inner(), nodes)?;
                depth = depth.max(d);
                args.push(e);
            }
            (Node::Call(name.as_str().to_string(), args), depth + 1)
        }
        Rule::expr => return build(p.into_inner(), nodes),
        r => unreachable!("primary {r:?}"),
    };
    count(nodes, depth, span.0)?;
    Ok((Expr { node, span }, depth))
}
#[cfg(test)]
mod tests {
    use super::*;

    /// The tree written back with every operation parenthesised.
    fn show(e: &Expr) -> String {
        match &e.node {
            Node::Num(v) => format!("{v}"),
            Node::Name(n) => n.clone(),
            Node::Neg(a) => format!("(-{})", show(a)),
            Node::Bin(op, a, b) => format!("({} {} {})", show(a), op.symbol(), show(b)),
            Node::Call(f, args) => {
                let args: Vec<String> = args.iter().map(show).collect();
                format!("{f}({})", args.join(", "))
            }
        }
    }

    fn p(text: &str) -> String {
        show(&parse(text).unwrap())
    }

    #[test]
    fn precedence_and_associativity() {
        assert_eq!(p("1 + 2 * 3"), "(1 + (2 * 3))");
        assert_eq!(p("a - b - c"), "((a - b) - c)");
        assert_eq!(p("a / b / c"), "((a / b) / c)");
        assert_eq!(p("a / b * c"), "((a / b) * c)");
        assert_eq!(p("2 ^ 3 ^ 2"), "(2 ^ (3 ^ 2))");
        assert_eq!(p("-x^2"), "(-(x ^ 2))");
        assert_eq!(p("-a * b"), "((-a) * b)");
        assert_eq!(p("a - -b"), "(a - (-b))");
        assert_eq!(p("a * -b"), "(a * (-b))");
        assert_eq!(p("2^-1"), "(2 ^ (-1))");
        assert_eq!(p("(a + b) * c"), "((a + b) * c)");
        assert_eq!(p("atan2(y, x - 1) + f()"), "(atan2(y, (x - 1)) + f())");
        assert_eq!(p("1e-3 + .5 + 2. + 3E+2"), "(((0.001 + 0.5) + 2) + 300)");
    }

    #[test]
    fn display_round_trips() {
        for text in [
            "a - (b - c)",
            "(a - b) - c",
            "-x ^ 2",
            "(-x) ^ 2",
            "2 ^ 3 ^ 2",
            "(2 ^ 3) ^ 2",
            "atan2(y, x) * (1 + z)",
        ] {
            let e = parse(text).unwrap();
            let again = parse(&e.to_string()).unwrap();
            assert_eq!(show(&e), show(&again), "{text} -> {e}");
        }
        assert_eq!(parse("(a - b) - c").unwrap().to_string(), "a - b - c");
    }

    #[test]
    fn spans_cover_their_text() {
        let text = "a + sin(b_2 * 3)";
        let e = parse(text).unwrap();
        assert_eq!(e.span, (0, text.len()));
        let Node::Bin(_, a, call) = &e.node else {
            panic!("{e:?}")
        };
        assert_eq!(&text[a.span.0..a.span.1], "a");
        assert_eq!(&text[call.span.0..call.span.1], "sin(b_2 * 3)");
    }

    #[test]
    fn syntax_errors_point_at_the_fault() {
        let e = parse("a + * b").unwrap_err();
        assert_eq!(e.offset, 4, "{e:?}");
        assert!(
            e.message.contains("expected a number, a name or `(`"),
            "{e:?}"
        );
        let e = parse("(a + b").unwrap_err();
        assert_eq!(e.offset, 6, "{e:?}");
        let e = parse("a b").unwrap_err();
        assert_eq!(e.offset, 2, "{e:?}");
        assert!(e.message.contains("found `b`"), "{e:?}");
        assert!(parse("").is_err());
        assert!(parse("1e999").unwrap_err().message.contains("too large"));
    }
}
