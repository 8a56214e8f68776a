//! Enums whose values front-ends offer by name: `--solver qr|gram` on the command line, `solver
//! = "qr"` in a run configuration, `"solver": "qr"` in `metrics.json`, the same words in a
//! Python keyword argument.
//!
//! [`choice!`](crate::choice!) declares such an enum once: each value's key and its help
//! (the variant's doc comment) come from the declaration, and `Display`, `FromStr` and
//! serde's `Serialize` / `Deserialize` all use that key, so the names cannot drift apart
//! between the library, its files and its front-ends. The library depends on no CLI crate:
//! the command line turns [`Choice::ALL`] into its possible values.

/// An enum of named values.
pub trait Choice: Sized + Copy + PartialEq + 'static {
    /// What the values choose, for messages (`solver`).
    const WHAT: &'static str;
    /// Every value, in help order.
    const ALL: &'static [Self];
    /// The keys of [`Choice::ALL`], in the same order.
    const KEYS: &'static [&'static str];
    /// The value's name on the command line and in files.
    fn key(self) -> &'static str;
    /// One paragraph of help for the value (its doc comment).
    fn help(self) -> &'static str;
    /// The value named `key`.
    fn from_key(key: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.key() == key)
    }
}

/// `a, b or c`, for messages.
pub fn one_of(keys: &[&str]) -> String {
    match keys {
        [] => String::new(),
        [one] => one.to_string(),
        [init @ .., last] => format!("{} or {last}", init.join(", ")),
    }
}

/// Declares an enum of named values and implements [`Choice`], `Display`, `FromStr` (an
/// [`Error::UnknownName`](crate::Error::UnknownName) for another name) and serde's traits
/// by key. Each variant is written `Name = "key"` under its doc comment (and `#[default]`
/// for the one `derive(Default)` picks).
#[macro_export]
macro_rules! choice {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident : $what:literal {
            $(
                $(#[$($attr:tt)*])*
                $variant:ident = $key:literal,
            )+
        }
    ) => {
        $(#[$meta])*
        $vis enum $name {
            $( $(#[$($attr)*])* $variant, )+
        }

        impl $crate::util::choice::Choice for $name {
            const WHAT: &'static str = $what;
            const ALL: &'static [Self] = &[$(Self::$variant),+];
            const KEYS: &'static [&'static str] = &[$($key),+];
            fn key(self) -> &'static str {
                match self { $(Self::$variant => $key),+ }
            }
            fn help(self) -> &'static str {
                match self {
                    $(Self::$variant => $crate::__choice_doc!([] $(#[$($attr)*])*).trim_ascii()),+
                }
            }
        }

        impl $name {
            /// The value's name on the command line and in files.
            pub fn key(self) -> &'static str {
                <Self as $crate::util::choice::Choice>::key(self)
            }
        }

        impl ::std::fmt::Display for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str(self.key())
            }
        }

        impl ::std::str::FromStr for $name {
            type Err = $crate::Error;
            fn from_str(s: &str) -> $crate::Result<Self> {
                <Self as $crate::util::choice::Choice>::from_key(s).ok_or_else(|| {
                    $crate::Error::UnknownName {
                        what: $what,
                        value: s.to_string(),
                        expected: $crate::util::choice::one_of(
                            <Self as $crate::util::choice::Choice>::KEYS,
                        ),
                    }
                })
            }
        }

        impl ::serde::Serialize for $name {
            fn serialize<S: ::serde::Serializer>(
                &self,
                s: S,
            ) -> ::std::result::Result<S::Ok, S::Error> {
                s.serialize_str(self.key())
            }
        }

        impl<'de> ::serde::Deserialize<'de> for $name {
            fn deserialize<D: ::serde::Deserializer<'de>>(
                d: D,
            ) -> ::std::result::Result<Self, D::Error> {
                let s = <::std::string::String as ::serde::Deserialize>::deserialize(d)?;
                <Self as $crate::util::choice::Choice>::from_key(&s).ok_or_else(|| {
                    <D::Error as ::serde::de::Error>::unknown_variant(
                        &s,
                        <Self as $crate::util::choice::Choice>::KEYS,
                    )
                })
            }
        }
    };
}

/// The doc comments among a variant's attributes, concatenated ([`choice!`](crate::choice!)).
#[doc(hidden)]
#[macro_export]
macro_rules! __choice_doc {
    ([$($acc:literal),*]) => { concat!($($acc),*) };
    ([$($acc:literal),*] #[doc = $d:literal] $($rest:tt)*) => {
        $crate::__choice_doc!([$($acc,)* $d] $($rest)*)
    };
    ([$($acc:literal),*] #[$($other:tt)*] $($rest:tt)*) => {
        $crate::__choice_doc!([$($acc),*] $($rest)*)
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kde::{Solver, Stabilize};
    use crate::system::SystemKind;

    #[test]
    fn a_choice_is_named_once_for_display_parsing_serde_and_help() {
        for &s in Solver::ALL {
            assert_eq!(s.to_string(), s.key());
            assert_eq!(s.key().parse::<Solver>().unwrap(), s);
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(json, format!("\"{}\"", s.key()));
            assert_eq!(serde_json::from_str::<Solver>(&json).unwrap(), s);
        }
        assert_eq!(Solver::KEYS, ["qr", "gram"]);
        assert!(Solver::Gram
            .help()
            .starts_with("The paper's normal equations"));
        // Multi-line doc comments are one paragraph of help.
        assert!(Stabilize::Norm
            .help()
            .contains("no transient growth either); convex"));
        let e = "pendulum2".parse::<SystemKind>().unwrap_err().to_string();
        assert_eq!(
            e,
            "unknown system `pendulum2` (expected pendulum or cable3)"
        );
        let e = serde_json::from_str::<Stabilize>("\"clip\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown variant `clip`"), "{e}");
        assert_eq!(one_of(&["a", "b", "c"]), "a, b or c");
    }
}
