//! A fixed dictionary on disk, and back: `dictionary.json` beside `A.npy` in a saved
//! model's directory (`bkde edmd`, a fit with inputs on a dictionary, the Python package's
//! `EDMD.save` and `EDMDc.save`).
//!
//! `dictionary.json` lists the parts in order (one part, or a union's), each with what
//! rebuilds it; the numbers travel in `.npy` files beside it, in f64, so that the loaded
//! dictionary lifts bit for bit as the one saved:
//!
//! - `rbf`: `kernel`, `count`, `sigma` (written as the shortest decimal that reads back to
//!   the same f64), and `dictionary_<k>.npy`, `(2 + count) x d`: the lower box corner, the
//!   inverse box widths, then the normalised centres;
//! - `polynomial`: `basis`, `index_set`, `degree`, `angles`, and `dictionary_<k>.npy`,
//!   `2 x d`: the lower box corner and `2 / (hi − lo)`;
//! - `switch`: `form`, `times`, `degree` (rebuilt from the model's system, whose switching
//!   functions they are);
//! - `encoder`: `hidden`, and `dictionary_<k>.npy`, `1 x P`: the weights in f64 (as
//!   [`HostEncoder::params`] orders them).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{file_error, read_saved_npy, write_json, write_npy};
use crate::encoder::HostEncoder;
use crate::error::{Error, Result};
use crate::observables::dictionary::Dictionary;
use crate::observables::polynomial::{angle_list, IndexSet, PolynomialDictionary, PolynomialSpec};
use crate::observables::switching::{SwitchDictionary, SwitchSpec};
use crate::observables::{Observables, PolyBasis, RbfDictionary, RbfKernel, SwitchForm};
use crate::system::System;

/// Format tag of `dictionary.json`.
pub const DICTIONARY_FORMAT: &str = "bkde-dictionary-1";

/// The file name of the description.
pub const DICTIONARY_FILE: &str = "dictionary.json";

/// `dictionary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct DictionaryFile {
    format: String,
    /// `d`.
    state_dim: usize,
    /// `d + m`.
    dim: usize,
    parts: Vec<Part>,
}

/// One part of the dictionary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
enum Part {
    Rbf {
        kernel: RbfKernel,
        count: usize,
        sigma: String,
        data: String,
    },
    Polynomial {
        basis: PolyBasis,
        index_set: IndexSet,
        degree: usize,
        angles: Vec<usize>,
        data: String,
    },
    Switch {
        form: SwitchForm,
        times: usize,
        degree: usize,
    },
    Encoder {
        hidden: Vec<usize>,
        data: String,
    },
}

/// Writes `dict` into the existing directory `dir`: `dictionary.json` and the parts'
/// `.npy` files.
pub fn save(dir: &Path, dict: &Dictionary) -> Result<()> {
    let d = dict.state_dim();
    let parts: Vec<&Dictionary> = match dict {
        Dictionary::Union(parts) => parts.iter().collect(),
        one => vec![one],
    };
    let mut described = Vec::with_capacity(parts.len());
    for (k, part) in parts.into_iter().enumerate() {
        let data = format!("dictionary_{k}.npy");
        let path = dir.join(&data);
        described.push(match part {
            Dictionary::Rbf(r) => {
                let (lo, inv_width) = r.normalisation();
                let rows: Vec<f64> = [lo, inv_width, r.centres()].concat();
                write_npy(&path, 2 + r.count(), d, &rows)?;
                Part::Rbf {
                    kernel: r.kernel(),
                    count: r.count(),
                    // Rust prints the shortest decimal that parses back to the same f64.
                    sigma: r.sigma().to_string(),
                    data,
                }
            }
            Dictionary::Polynomial(p) => {
                let (lo, scale) = p.normalisation();
                write_npy(&path, 2, d, &[lo, scale].concat())?;
                let spec = p.spec();
                Part::Polynomial {
                    basis: spec.basis,
                    index_set: spec.index_set,
                    degree: spec.degree,
                    angles: angle_list(spec.angles),
                    data,
                }
            }
            Dictionary::Switch(s) => {
                let spec = s.spec();
                Part::Switch {
                    form: spec.form,
                    times: spec.times,
                    degree: spec.degree,
                }
            }
            Dictionary::Encoder(e) => {
                let params = e.params();
                write_npy(&path, 1, params.len(), &params)?;
                Part::Encoder {
                    hidden: e.hidden(),
                    data,
                }
            }
            Dictionary::Union(_) => unreachable!("Dictionary::union flattens unions"),
        });
    }
    let file = DictionaryFile {
        format: DICTIONARY_FORMAT.into(),
        state_dim: d,
        dim: dict.dim(),
        parts: described,
    };
    write_json(&dir.join(DICTIONARY_FILE), &file)
}

/// The dictionary saved in `dir` by [`save`], for the system `sys` (the model's: its
/// state dimension, and the switching functions of switch observables). Every error
/// names the file it is about.
pub fn load(dir: &Path, sys: &dyn System) -> Result<Dictionary> {
    let path = dir.join(DICTIONARY_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let file: DictionaryFile = serde_json::from_str(&text)
        .map_err(|e| file_error(&path, format!("not a bkde dictionary description ({e})")))?;
    if file.format != DICTIONARY_FORMAT {
        return Err(file_error(
            &path,
            format!(
                "dictionary format `{}` (expected `{DICTIONARY_FORMAT}`)",
                file.format
            ),
        ));
    }
    let d = sys.dim();
    if file.state_dim != d {
        return Err(file_error(
            &path,
            format!(
                "a dictionary of {} states, the {} system has {d}",
                file.state_dim,
                sys.name()
            ),
        ));
    }
    if file.parts.is_empty() {
        return Err(file_error(&path, "no parts"));
    }
    let mut parts = Vec::with_capacity(file.parts.len());
    for part in &file.parts {
        let built = load_part(dir, part, sys).map_err(|e| match e {
            e @ Error::File { .. } => e,
            e => file_error(&path, e.to_string()),
        })?;
        parts.push(built);
    }
    let dict = match parts.len() {
        1 => parts.remove(0),
        _ => Dictionary::union(parts).map_err(|e| file_error(&path, e.to_string()))?,
    };
    if dict.dim() != file.dim {
        return Err(file_error(
            &path,
            format!("its parts lift to {}, it says {}", dict.dim(), file.dim),
        ));
    }
    Ok(dict)
}

/// One part, its numbers read from its `.npy` file and checked against its description.
fn load_part(dir: &Path, part: &Part, sys: &dyn System) -> Result<Dictionary> {
    let d = sys.dim();
    // A part's data file: a plain file name beside dictionary.json, of `rows x cols`
    // (`None`: any number of rows).
    let read = |name: &str, rows: Option<usize>, cols: usize| -> Result<Vec<f64>> {
        let plain = Path::new(name)
            .file_name()
            .is_some_and(|f| f == std::ffi::OsStr::new(name));
        if !plain {
            return Err(file_error(
                &dir.join(DICTIONARY_FILE),
                format!("data file `{name}` is not a file name beside it"),
            ));
        }
        read_saved_npy(&dir.join(name), rows, cols, "")
    };
    Ok(match part {
        Part::Rbf {
            kernel,
            count,
            sigma,
            data,
        } => {
            let sigma: f64 = sigma
                .parse()
                .map_err(|_| Error::invalid("rbf sigma", sigma, "a number written as a string"))?;
            let mut v = read(data, Some(2 + count), d)?;
            let centres = v.split_off(2 * d);
            let inv_width = v.split_off(d);
            Dictionary::Rbf(RbfDictionary::from_normalisation(
                v, inv_width, centres, sigma, *kernel,
            )?)
        }
        Part::Polynomial {
            basis,
            index_set,
            degree,
            angles,
            data,
        } => {
            let spec = PolynomialSpec {
                basis: *basis,
                degree: *degree,
                index_set: *index_set,
                angles: 0,
            }
            .with_angles(angles)?;
            let mut v = read(data, Some(2), d)?;
            let scale = v.split_off(d);
            Dictionary::Polynomial(PolynomialDictionary::from_normalisation(spec, v, scale)?)
        }
        Part::Switch {
            form,
            times,
            degree,
        } => Dictionary::Switch(SwitchDictionary::new(
            sys,
            SwitchSpec {
                times: *times,
                degree: *degree,
                form: *form,
            },
        )?),
        Part::Encoder { hidden, data } => {
            crate::encoder::model::check_architecture(d, hidden)?;
            // Per layer `W` (out x in) and `b`.
            let n_params = hidden
                .iter()
                .scan(d, |fan_in, &out| {
                    let n = out * (*fan_in + 1);
                    *fan_in = out;
                    Some(n)
                })
                .sum();
            let params = read(data, Some(1), n_params)?;
            Dictionary::Encoder(HostEncoder::from_params(d, hidden, &params)?)
        }
    })
}
