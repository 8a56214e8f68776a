//! The expression language of system files: parsing into an operator tree with spans.
//!
//! `+ - * / ^`, unary minus, parentheses, numbers (`1`, `0.5`, `1e-3`), names and calls
//! `f(a, b)`. Precedence, lowest first: `+ -` (left), `* /` (left), unary `-`, `^` (right),
//! so `-x^2 = -(x^2)`, `2^3^2 = 2^9` and `a - b - c = (a - b) - c`, as in mathematics and
//! in Python (`**`). The grammar is `expr.pest`; pest's Pratt parser applies the precedence.

use std::sync::LazyLock;

use pest::iterators::Pairs;
use pest::pratt_parser::{Assoc, Op, PrattParser};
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

static PRATT: LazyLock<PrattParser<Rule>> = LazyLock::new(|| {
    PrattParser::new()
        .op(Op::infix(Rule::add, Assoc::Left) | Op::infix(Rule::sub, Assoc::Left))
        .op(Op::infix(Rule::mul, Assoc::Left) | Op::infix(Rule::div, Assoc::Left))
        .op(Op::prefix(Rule::neg))
        .op(Op::infix(Rule::pow, Assoc::Right))
});

/// Parses one expression.
pub fn parse(text: &str) -> Result<Expr, SyntaxError> {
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
    build(expr.into_inner())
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

fn build(pairs: Pairs<Rule>) -> Result<Expr, SyntaxError> {
    PRATT
        .map_primary(|p| -> Result<Expr, SyntaxError> {
            let span = span_of(&p);
            match p.as_rule() {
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
                    Ok(Expr {
                        node: Node::Num(v),
                        span,
                    })
                }
                Rule::ident => Ok(Expr {
                    node: Node::Name(p.as_str().to_string()),
                    span,
                }),
                Rule::call => {
                    let mut inner = p.into_inner();
                    let name = inner.next().expect("a call starts with its name");
                    let args = inner
                        .map(|a| build(a.into_inner()))
                        .collect::<Result<Vec<_>, _>>()?;
                    Ok(Expr {
                        node: Node::Call(name.as_str().to_string(), args),
                        span,
                    })
                }
                Rule::expr => build(p.into_inner()),
                r => unreachable!("primary {r:?}"),
            }
        })
        .map_prefix(|op, rhs| {
            let rhs = rhs?;
            let span = (op.as_span().start(), rhs.span.1);
            Ok(Expr {
                node: Node::Neg(Box::new(rhs)),
                span,
            })
        })
        .map_infix(|lhs, op, rhs| {
            let (lhs, rhs) = (lhs?, rhs?);
            let op = match op.as_rule() {
                Rule::add => BinOp::Add,
                Rule::sub => BinOp::Sub,
                Rule::mul => BinOp::Mul,
                Rule::div => BinOp::Div,
                Rule::pow => BinOp::Pow,
                r => unreachable!("infix {r:?}"),
            };
            let span = (lhs.span.0, rhs.span.1);
            Ok(Expr {
                node: Node::Bin(op, Box::new(lhs), Box::new(rhs)),
                span,
            })
        })
        .parse(pairs)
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
