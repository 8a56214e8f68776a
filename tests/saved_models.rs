//! Every fit is a saved model: an EDMD run of each dictionary kind writes `model/`, and the
//! model loaded from it lifts, holds `A` and predicts bit for bit as the run's own; a
//! broken dictionary description is a clear error naming its file.

use bkde::experiment::edmd::{self, EdmdConfig, EdmdRun};
use bkde::experiment::Env;
use bkde::experiment::{DictionarySpec, EncoderSpec, RbfSpec, Validation};
use bkde::fit::eval::{predict, Model, Rollout};
use bkde::kde::{Stabilize, StabilizeOptions};
use bkde::observables::dictionary::Dictionary;
use bkde::observables::polynomial::{IndexSet, PolyBasis, PolynomialSpec};
use bkde::observables::switching::SwitchSpec;
use bkde::observables::RbfKernel;
use bkde::report::model::{self, LoadedModel, ObservablesKind};
use bkde::report::{write_edmd, OutputDir};
use bkde::sampling::SampleRequest;
use bkde::system::SystemKind;
use bkde::Observables;

/// A small EDMD run of `dictionary` on `system` (4,000 raw Halton indices, 8 validation
/// trajectories of 20 steps).
fn config(system: SystemKind, dictionary: DictionarySpec) -> EdmdConfig {
    let mut c = EdmdConfig::new(system);
    c.samples = SampleRequest::Raw(4_000);
    c.validation = Validation::Seeded { count: 8, seed: 3 };
    c.steps = Some(20);
    c.dictionary = dictionary;
    c
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Saves `run` as `bkde edmd` does and loads its model back.
fn save_and_load(run: &EdmdRun, dir: &std::path::Path) -> LoadedModel {
    let committed = write_edmd(run, OutputDir::create(dir, "edmd").unwrap()).unwrap();
    model::load(&committed.path).unwrap()
}

/// The loaded model is the run's: the same `A`, the same lift of every validation state,
/// the same re-encoded and linear predictions, bit for bit.
fn assert_same_model(run: &EdmdRun, loaded: &LoadedModel, what: &str) {
    assert_eq!(
        loaded.info.observables,
        ObservablesKind::Dictionary,
        "{what}"
    );
    assert_eq!(loaded.info.method, "edmd", "{what}");
    assert!(loaded.encoder().is_none(), "{what}");
    assert_eq!(
        bits(loaded.a.as_slice()),
        bits(run.method.a.as_slice()),
        "{what}: A"
    );
    let xs = run.validation.as_slice();
    let m = run.dictionary.dim();
    assert_eq!(loaded.observables.dim(), m, "{what}");
    let n = xs.len() / run.state_names.len();
    let (mut z_run, mut z_loaded) = (vec![0.0; n * m], vec![0.0; n * m]);
    run.dictionary.lift_batch(xs, &mut z_run).unwrap();
    loaded.observables.lift_batch(xs, &mut z_loaded).unwrap();
    assert_eq!(bits(&z_run), bits(&z_loaded), "{what}: lift");
    let x0 = run.validation.initial_states();
    let steps = run.validation.n_states() - 1;
    let again = predict(
        Model::autonomous(&loaded.a),
        &loaded.observables,
        &x0,
        steps,
        Rollout::Reencode,
    )
    .unwrap();
    assert_eq!(
        bits(again.as_slice()),
        bits(run.method.prediction.as_slice()),
        "{what}: the re-encoded predictions"
    );
}

#[test]
fn every_dictionary_kind_saves_a_model_that_predicts_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let legendre_angle = PolynomialSpec::legendre(6).with_angles(&[0]).unwrap();
    let cases: Vec<(&str, EdmdConfig)> = vec![
        (
            "gaussians",
            config(
                SystemKind::Pendulum,
                DictionarySpec::Rbf(RbfSpec::halton(30)),
            ),
        ),
        (
            "thin-plate splines",
            config(
                SystemKind::Pendulum,
                DictionarySpec::Rbf(RbfSpec {
                    kernel: RbfKernel::ThinPlate,
                    ..RbfSpec::halton(20)
                }),
            ),
        ),
        (
            "trigonometric legendre",
            config(
                SystemKind::Pendulum,
                DictionarySpec::Polynomial(legendre_angle),
            ),
        ),
        (
            "hyperbolic chebyshev",
            config(
                SystemKind::Pendulum,
                DictionarySpec::Polynomial(PolynomialSpec {
                    basis: PolyBasis::Chebyshev,
                    degree: 8,
                    index_set: IndexSet::Hyperbolic,
                    angles: 0,
                }),
            ),
        ),
        (
            "legendre + gaussians",
            config(
                SystemKind::Pendulum,
                DictionarySpec::Union(vec![
                    DictionarySpec::Polynomial(PolynomialSpec::legendre(4)),
                    DictionarySpec::Rbf(RbfSpec::halton(20)),
                ]),
            ),
        ),
        (
            "cable3 legendre 2 + switch integrals",
            config(
                SystemKind::Cable3,
                DictionarySpec::Union(vec![
                    DictionarySpec::Polynomial(PolynomialSpec::legendre(2)),
                    DictionarySpec::Switch(SwitchSpec {
                        times: 3,
                        degree: 1,
                        form: bkde::observables::SwitchForm::Integrals,
                    }),
                ]),
            ),
        ),
        ("a trained encoder beside legendre polynomials", {
            let mut c = config(
                SystemKind::Pendulum,
                DictionarySpec::Polynomial(PolynomialSpec::legendre(4)).with_encoder(EncoderSpec {
                    hidden: vec![8],
                    seed: 1,
                }),
            );
            c.train.steps = 3;
            c
        }),
    ];
    for (k, (what, c)) in cases.into_iter().enumerate() {
        let run = edmd::run(&c, &Env::cpu()).unwrap();
        let loaded = save_and_load(&run, &dir.path().join(format!("run{k}")));
        assert_same_model(&run, &loaded, what);
        if what.starts_with("a trained encoder") {
            let Dictionary::Union(parts) = &loaded.observables else {
                panic!("{what}: not a union");
            };
            assert!(
                matches!(parts.last(), Some(Dictionary::Encoder(_))),
                "{what}"
            );
            assert!(run.training.is_some(), "{what}: the encoder was trained");
        }
    }
}

/// A run with a stable variant saves it beside `A` (`predict --stable` rolls it out).
#[test]
fn a_stable_variant_is_saved_beside_the_dictionary_model() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(
        SystemKind::Pendulum,
        DictionarySpec::Rbf(RbfSpec::halton(30)),
    );
    c.stabilize = StabilizeOptions {
        method: Stabilize::Schur,
        ..StabilizeOptions::default()
    };
    let run = edmd::run(&c, &Env::cpu()).unwrap();
    let loaded = save_and_load(&run, dir.path());
    let st = run.method.stable.as_ref().expect("a stable variant");
    let info = loaded
        .info
        .stable
        .as_ref()
        .expect("model.json describes it");
    assert_eq!(info.method, "schur");
    assert_eq!(
        bits(loaded.stable.as_ref().unwrap().as_slice()),
        bits(st.report.a.as_slice())
    );
}

/// Each field of a dictionary description that does not fit is refused, naming the file.
#[test]
fn a_broken_dictionary_description_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let c = config(
        SystemKind::Pendulum,
        DictionarySpec::Union(vec![
            DictionarySpec::Polynomial(PolynomialSpec::legendre(4)),
            DictionarySpec::Rbf(RbfSpec::halton(10)),
        ]),
    );
    let run = edmd::run(&c, &Env::cpu()).unwrap();
    let base = dir.path().join("good");
    write_edmd(&run, OutputDir::create(&base, "edmd").unwrap()).unwrap();
    let json = std::fs::read_to_string(base.join("model/dictionary.json")).unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&std::path::Path)>, &str)> = vec![
        (
            "state dimension",
            Box::new(|m| edit(m, "\"state_dim\": 2", "\"state_dim\": 3")),
            "a dictionary of 3 states",
        ),
        (
            "dimension",
            Box::new(|m| edit(m, "\"dim\": 25", "\"dim\": 26")),
            "its parts lift to 25, it says 26",
        ),
        (
            "a path for a data file",
            Box::new(|m| edit(m, "\"dictionary_1.npy\"", "\"../../x.npy\"")),
            "is not a file name beside it",
        ),
        (
            "the RBF count",
            Box::new(|m| edit(m, "\"count\": 10", "\"count\": 11")),
            "expected 13x2",
        ),
        (
            "a missing data file",
            Box::new(|m| std::fs::remove_file(m.join("dictionary_0.npy")).unwrap()),
            "dictionary_0.npy",
        ),
        (
            "the format",
            Box::new(|m| edit(m, "bkde-dictionary-1", "bkde-dictionary-9")),
            "dictionary format `bkde-dictionary-9`",
        ),
        (
            "the width",
            Box::new(|m| edit(m, "\"sigma\": \"", "\"sigma\": \"x")),
            "rbf sigma",
        ),
    ];
    assert!(json.contains("\"dim\": 25"), "{json}");
    for (k, (what, break_it, says)) in cases.into_iter().enumerate() {
        let copy = dir.path().join(format!("bad{k}"));
        copy_dir(&base, &copy);
        break_it(&copy.join("model"));
        let err = model::load(&copy).unwrap_err().to_string();
        assert!(err.contains(says), "{what}: {err}");
        assert!(err.contains("dictionary"), "{what}: names the file: {err}");
    }
}

fn edit(model: &std::path::Path, from: &str, to: &str) {
    let path = model.join("dictionary.json");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains(from), "{from} not in {text}");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}
