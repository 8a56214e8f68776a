//! The functions of the system-file language: names, arity, their f64 and lane-wise
//! evaluation (the same operations the bytecode runs and constant folding uses).

use crate::system::Lanes;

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
pub(super) fn lanes1(a: &Lanes, f: impl Fn(f64) -> f64) -> Lanes {
    std::array::from_fn(|l| f(a[l]))
}

#[inline]
pub(super) fn lanes2(a: &Lanes, b: &Lanes, f: impl Fn(f64, f64) -> f64) -> Lanes {
    std::array::from_fn(|l| f(a[l], b[l]))
}

impl Func {
    /// [`Func::eval1`] on every lane, the match taken once.
    #[inline]
    pub(super) fn eval1_lanes(self, a: &Lanes) -> Lanes {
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
    pub(super) fn eval2_lanes(self, a: &Lanes, b: &Lanes) -> Lanes {
        match self {
            Self::Min => lanes2(a, b, f64::min),
            Self::Max => lanes2(a, b, f64::max),
            Self::Atan2 => lanes2(a, b, f64::atan2),
            f => lanes2(a, b, |x, y| f.eval2(x, y)),
        }
    }
}
