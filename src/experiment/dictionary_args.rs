//! The dictionary a front-end describes (`bkde edmd`'s flags, the Python package's
//! keywords), turned into a [`DictionarySpec`] and the selection's grid in one place: the
//! front-ends only map their names onto [`DictionaryArgs`], so the defaults, the checks
//! and the grid's overrides cannot drift apart between them.

use super::select::SelectOptions;
use super::{DictionaryKind, DictionarySpec, EncoderSpec, RbfSpec};
use crate::error::{Error, Result};
use crate::observables::polynomial::{IndexSet, PolyBasis, PolynomialSpec};
use crate::observables::switching::{SwitchForm, SwitchSpec};
use crate::observables::{RbfWidth, DEFAULT_WIDTH_FACTOR};
use crate::system::System;

/// Gaussian RBFs of the default dictionary (and of `fit-inputs`' EDMD baseline).
pub const DEFAULT_RBF_COUNT: usize = 100;

/// Largest degree of the polynomial dictionaries.
pub const DEFAULT_DEGREE: usize = 10;

/// The switch observables' settings as given (`None`: [`SwitchSpec::default`]'s).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[non_exhaustive]
pub struct SwitchArgs {
    pub form: Option<SwitchForm>,
    pub times: Option<usize>,
    pub degree: Option<usize>,
}

/// The overrides of the selection's grid ([`SelectOptions::default_for`]); `None` keeps
/// that part of the grid.
#[derive(Debug, Clone, Default, PartialEq)]
#[non_exhaustive]
pub struct SelectArgs {
    /// Polynomial degrees (0s dropped; the basis: the dictionary's if it is a polynomial
    /// one, else Legendre; the index set: [`DictionaryArgs::index_set`]).
    pub degrees: Option<Vec<usize>>,
    /// Gaussian RBF counts (0s dropped).
    pub rbf: Option<Vec<usize>>,
    /// Unions of Legendre polynomials and Gaussian RBFs, `(degree, count)`, added.
    pub unions: Option<Vec<(usize, usize)>>,
    /// Cut-offs.
    pub rconds: Option<Vec<f64>>,
}

/// A dictionary as a front-end describes it, with today's defaults ([`Default`]).
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub struct DictionaryArgs {
    pub kind: DictionaryKind,
    /// Gaussian RBFs (or thin-plate splines) at the first Halton points of the region.
    pub rbf: usize,
    /// RBF centres in state units, row-major (replace the Halton points).
    pub rbf_centres: Option<Vec<f64>>,
    /// RBF width σ in box-normalised units (replaces the factor).
    pub rbf_width: Option<f64>,
    /// RBF width as a multiple of the mean centre spacing.
    pub rbf_width_factor: f64,
    pub degree: usize,
    pub index_set: IndexSet,
    /// Coordinates that are angles (the polynomials' trigonometric family).
    pub angles: Vec<usize>,
    pub switch: SwitchArgs,
    /// An encoder added to the dictionary (trained with it).
    pub encoder: Option<EncoderSpec>,
    /// Choose the dictionary and cut-off from a grid first.
    pub select: Option<SelectArgs>,
}

impl Default for DictionaryArgs {
    /// 100 Gaussian RBFs 4x their spacing wide; for the polynomial kinds, total degree 10;
    /// the default switch observables; no encoder, no selection.
    fn default() -> Self {
        Self {
            kind: DictionaryKind::Rbf,
            rbf: DEFAULT_RBF_COUNT,
            rbf_centres: None,
            rbf_width: None,
            rbf_width_factor: DEFAULT_WIDTH_FACTOR,
            degree: DEFAULT_DEGREE,
            index_set: IndexSet::Total,
            angles: Vec::new(),
            switch: SwitchArgs::default(),
            encoder: None,
            select: None,
        }
    }
}

/// What [`DictionaryArgs::into_spec`] gives: the dictionary, and the selection's grid when
/// one is asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct DictionaryChoice {
    pub dictionary: DictionarySpec,
    pub select: Option<SelectOptions>,
}

impl DictionaryArgs {
    /// Whether the kind has RBFs (Gaussians or thin-plate splines).
    pub fn has_rbf(&self) -> bool {
        matches!(
            self.kind,
            DictionaryKind::Rbf
                | DictionaryKind::LegendreRbf
                | DictionaryKind::ThinPlate
                | DictionaryKind::LegendreThinPlate
        )
    }

    /// The dictionary and the selection's grid for `sys`, checked: settings the kind does
    /// not have (centres without RBFs, switch settings without switch observables), an
    /// encoder with a selection, and bad angle coordinates are errors. The values
    /// themselves (counts, degrees, widths) are checked where the dictionary is built.
    pub fn into_spec(self, sys: &dyn System) -> Result<DictionaryChoice> {
        if self.rbf_centres.is_some() && !self.has_rbf() {
            return Err(Error::Conflict {
                given: format!(
                    "RBF centres are given, and the {} dictionary has no RBFs",
                    self.kind
                ),
                expected:
                    "centres with a dictionary of RBFs (rbf, thin-plate, or a union with them)"
                        .into(),
            });
        }
        let s = self.switch;
        let given = [
            s.form.map(|_| "the switch form"),
            s.times.map(|_| "the switch times"),
            s.degree.map(|_| "the switch degree"),
        ];
        let switched = self.kind == DictionaryKind::LegendreSwitch;
        if let (Some(what), false) = (given.iter().flatten().next(), switched) {
            return Err(Error::Conflict {
                given: format!(
                    "{what} sets the switch observables, which only the legendre+switch dictionary has (this dictionary: {})",
                    self.kind
                ),
                expected: "the switch settings with --dictionary legendre+switch only".into(),
            });
        }
        if self.encoder.is_some() && self.select.is_some() {
            return Err(Error::Conflict {
                given: "an encoder is added to one dictionary, and the selection chooses among fixed ones".into(),
                expected: "use one of them".into(),
            });
        }
        let rbf = RbfSpec {
            count: self.rbf,
            centres: self.rbf_centres,
            width: match self.rbf_width {
                Some(s) => RbfWidth::Absolute(s),
                None => RbfWidth::Spacing(self.rbf_width_factor),
            },
            ..RbfSpec::halton(self.rbf)
        };
        let poly = PolynomialSpec {
            basis: PolyBasis::Legendre,
            degree: self.degree,
            index_set: self.index_set,
            angles: 0,
        }
        .with_angles(&self.angles)?;
        let mut dictionary = DictionarySpec::of_kind(self.kind, rbf, poly);
        let default = SwitchSpec::default();
        dictionary.set_switch(SwitchSpec {
            times: s.times.unwrap_or(default.times),
            degree: s.degree.unwrap_or(default.degree),
            form: s.form.unwrap_or(default.form),
        });
        let select = match self.select {
            None => None,
            Some(args) => {
                // The switch union the settings describe is one more candidate.
                let union = switched.then(|| dictionary.clone());
                Some(grid(sys, &args, self.kind, self.index_set, union).with_angles(poly.angles))
            }
        };
        if let Some(encoder) = self.encoder {
            dictionary = dictionary.with_encoder(encoder);
        }
        Ok(DictionaryChoice { dictionary, select })
    }
}

/// The selection's grid for `sys` with the overrides `args`.
fn grid(
    sys: &dyn System,
    args: &SelectArgs,
    kind: DictionaryKind,
    index_set: IndexSet,
    switch_union: Option<DictionarySpec>,
) -> SelectOptions {
    let mut opts = SelectOptions::default_for(sys);
    if let Some(degrees) = &args.degrees {
        let basis = match kind {
            DictionaryKind::Chebyshev => PolyBasis::Chebyshev,
            _ => PolyBasis::Legendre,
        };
        opts.dictionaries
            .retain(|d| !matches!(d, DictionarySpec::Polynomial(_)));
        let degrees: Vec<usize> = degrees.iter().copied().filter(|&p| p > 0).collect();
        opts.dictionaries
            .extend(SelectOptions::polynomials(&degrees, basis, index_set));
    }
    if let Some(counts) = &args.rbf {
        opts.dictionaries
            .retain(|d| !matches!(d, DictionarySpec::Rbf(_)));
        opts.dictionaries.extend(
            counts
                .iter()
                .filter(|&&c| c > 0)
                .map(|&c| DictionarySpec::Rbf(RbfSpec::halton(c))),
        );
    }
    if let Some(union) = switch_union {
        opts = opts.with_candidate(union);
    }
    if let Some(unions) = &args.unions {
        opts.dictionaries
            .extend(unions.iter().map(|&(degree, rbf)| {
                DictionarySpec::Union(vec![
                    DictionarySpec::Polynomial(PolynomialSpec {
                        basis: PolyBasis::Legendre,
                        degree,
                        index_set,
                        angles: 0,
                    }),
                    DictionarySpec::Rbf(RbfSpec::halton(rbf)),
                ])
            }));
    }
    if let Some(r) = &args.rconds {
        opts.rconds = r.iter().map(|&r| Some(r)).collect();
    }
    opts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::system::SystemKind;

    fn pendulum() -> Box<dyn System> {
        SystemKind::Pendulum.build(Default::default()).unwrap()
    }

    #[test]
    fn the_defaults_are_the_default_dictionary() {
        let chosen = DictionaryArgs::default()
            .into_spec(pendulum().as_ref())
            .unwrap();
        assert_eq!(chosen.dictionary, DictionarySpec::default());
        assert_eq!(chosen.select, None);
    }

    #[test]
    fn settings_the_kind_does_not_have_are_refused() {
        let sys = pendulum();
        let refused = |args: DictionaryArgs, says: &str| {
            let err = args.into_spec(sys.as_ref()).unwrap_err().to_string();
            assert!(err.contains(says), "{err}");
        };
        let legendre = DictionaryArgs {
            kind: DictionaryKind::Legendre,
            ..Default::default()
        };
        refused(
            DictionaryArgs {
                rbf_centres: Some(vec![0.0, 0.0]),
                ..legendre.clone()
            },
            "has no RBFs",
        );
        refused(
            DictionaryArgs {
                switch: SwitchArgs {
                    times: Some(3),
                    ..Default::default()
                },
                ..legendre.clone()
            },
            "the switch times sets the switch observables",
        );
        refused(
            DictionaryArgs {
                encoder: Some(EncoderSpec {
                    hidden: vec![4],
                    seed: 0,
                }),
                select: Some(SelectArgs::default()),
                ..legendre
            },
            "use one of them",
        );
    }

    /// The grid's polynomial degrees take a Chebyshev dictionary's basis, the angles hold
    /// for every polynomial candidate, and unions are added.
    #[test]
    fn the_selection_grid_takes_the_overrides() {
        let chosen = DictionaryArgs {
            kind: DictionaryKind::Chebyshev,
            angles: vec![0],
            select: Some(SelectArgs {
                degrees: Some(vec![0, 3]),
                rbf: Some(vec![0]),
                unions: Some(vec![(2, 5)]),
                rconds: Some(vec![0.0]),
            }),
            ..Default::default()
        }
        .into_spec(pendulum().as_ref())
        .unwrap();
        let grid = chosen.select.unwrap();
        assert_eq!(grid.rconds, vec![Some(0.0)]);
        let labels: Vec<String> = grid.dictionaries.iter().map(|d| d.label()).collect();
        assert_eq!(labels, ["chebyshev total 3", "legendre total 2 + rbf 5 x4"]);
        for d in &grid.dictionaries {
            let poly = match d {
                DictionarySpec::Polynomial(p) => *p,
                DictionarySpec::Union(parts) => match parts[0] {
                    DictionarySpec::Polynomial(p) => p,
                    _ => panic!("{d:?}"),
                },
                _ => panic!("{d:?}"),
            };
            assert_eq!(poly.angles, 1, "{d:?}");
        }
    }
}
