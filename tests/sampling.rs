//! Energy-bounded Halton sample sets.

use bkde::sampling::{sample, SampleRequest};
use bkde::system::{Cable3, Cable3Params, Pendulum, PendulumParams, System};
use bkde::{Cpu, Error};

fn pendulum() -> Pendulum {
    Pendulum::new(PendulumParams::default()).unwrap()
}

#[test]
fn pendulum_80000_raw_indices_keep_the_papers_51558() {
    let set = sample(&Cpu, &pendulum(), SampleRequest::Raw(80_000), 0, &|_| {}).unwrap();
    assert_eq!(set.len(), 51_558);
    assert_eq!(set.raw_count, 80_000);
}

/// DESIGN.md and the issue quote 25,788 for indices 0..40000 (the paper's Fig. 1 N). The
/// same rule that reproduces 51,558 exactly gives 25,779 here, and an independent exact
/// Python check of the same rule agrees; 25,788 is first reached at 40,012 raw indices.
/// The set is nested in the 80,000 one, so no rule can move one count without the other.
#[test]
fn pendulum_40000_raw_indices_keep_25779_and_fig1_count_is_reached_at_40012() {
    let p = pendulum();
    let set = sample(&Cpu, &p, SampleRequest::Raw(40_000), 0, &|_| {}).unwrap();
    assert_eq!(set.len(), 25_779);
    let fig1 = sample(&Cpu, &p, SampleRequest::Accepted(25_788), 0, &|_| {}).unwrap();
    assert_eq!(fig1.raw_count, 40_012);
}

#[test]
fn accepted_request_gives_exactly_that_many_in_index_order() {
    let sys = Cable3::new(Cable3Params::default()).unwrap();
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(3_000), 17, &|_| {}).unwrap();
    assert_eq!(set.len(), 3_000);
    assert!(set.indices.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(set.raw_count, set.indices[2_999] + 1 - 17);
    // About 5.5 % of the cable box is in the region (DESIGN.md).
    assert!(
        (0.045..0.065).contains(&set.acceptance()),
        "{}",
        set.acceptance()
    );
}

#[test]
fn samples_lie_in_the_box_and_under_the_energy_bound() {
    let systems: [Box<dyn System>; 2] = [
        Box::new(pendulum()),
        Box::new(Cable3::new(Cable3Params::default()).unwrap()),
    ];
    for sys in &systems {
        let set = sample(
            &Cpu,
            sys.as_ref(),
            SampleRequest::Accepted(5_000),
            0,
            &|_| {},
        )
        .unwrap();
        for x in set.states.chunks_exact(sys.dim()) {
            assert!(
                sys.in_region(x),
                "{} sample {x:?} outside the region",
                sys.name()
            );
        }
    }
}

#[test]
fn block_streaming_does_not_change_the_set() {
    // More than one streaming block (2^18 indices) must give the prefix of one long draw.
    let p = pendulum();
    let long = sample(&Cpu, &p, SampleRequest::Raw(600_000), 0, &|_| {}).unwrap();
    let short = sample(&Cpu, &p, SampleRequest::Raw(300_000), 0, &|_| {}).unwrap();
    assert_eq!(&long.states[..short.states.len()], &short.states[..]);
    let rest = sample(&Cpu, &p, SampleRequest::Raw(300_000), 300_000, &|_| {}).unwrap();
    assert_eq!(&long.states[short.states.len()..], &rest.states[..]);
}

#[test]
fn zero_samples_is_a_clear_error() {
    let err = sample(&Cpu, &pendulum(), SampleRequest::Raw(0), 0, &|_| {}).unwrap_err();
    assert!(matches!(err, Error::EmptySampleSet(_)), "{err}");
    let err = sample(&Cpu, &pendulum(), SampleRequest::Accepted(0), 0, &|_| {}).unwrap_err();
    assert!(matches!(err, Error::EmptySampleSet(_)), "{err}");
    let err = sample(&Cpu, &pendulum(), SampleRequest::Raw(1 << 40), 0, &|_| {}).unwrap_err();
    assert!(matches!(err, Error::InvalidParameter { .. }), "{err}");
    // One raw index at the box corner (index 0) lies outside the region: empty, not a panic.
    let err = sample(&Cpu, &pendulum(), SampleRequest::Raw(1), 0, &|_| {}).unwrap_err();
    assert!(matches!(err, Error::EmptySampleSet(_)), "{err}");
}

/// A disc of radius `r` in the box [-1, 1]²: the region accepts π r² / 4 of the box.
fn disc(r2: &str) -> bkde::system::FileSystem {
    let text = format!(
        "states = [\"x\", \"v\"]\ndt = 0.1\nenergy = \"x^2 + v^2\"\nh_max = {r2}\n\n\
         [rhs]\nx = \"v\"\nv = \"-x\"\n\n[box]\nx = [-1, 1]\nv = [-1, 1]\n"
    );
    bkde::system::FileSystem::parse(std::path::Path::new("disc.toml"), &text, Default::default())
        .unwrap()
}

#[test]
fn an_accepted_request_a_sparse_region_cannot_meet_is_refused_early() {
    // r² = 1e-6: about 1 in 1.3e6 points. 1e5 of them need ~1.3e11 indices, past the 2^32
    // an accepted request may draw: refused after the probe's 2^22 indices, naming the
    // rate, instead of drawing 2^32 (or, before, toward 2^53).
    let sys = disc("1e-6");
    let seen = std::cell::Cell::new(0u64);
    let err = sample(&Cpu, &sys, SampleRequest::Accepted(100_000), 0, &|d| {
        seen.set(d)
    })
    .unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::EmptySampleSet(_)), "{msg}");
    assert!(
        msg.contains("region accepts") && msg.contains("raw indices"),
        "{msg}"
    );
    assert!(
        seen.get() < 1 << 23,
        "drew {} indices before refusing",
        seen.get()
    );
    // A request the region can meet still runs: 3 points (~4e6 indices).
    let set = sample(&Cpu, &sys, SampleRequest::Accepted(3), 0, &|_| {}).unwrap();
    assert_eq!(set.len(), 3);
    assert!(set
        .states
        .chunks(2)
        .all(|x| x[0] * x[0] + x[1] * x[1] <= 1e-6));
    // A region of one point (h_max = 0 at the origin): refused once the indices drawn
    // without a point say the request is out of reach, far below 2^32 for 1000 points.
    let point = disc("0");
    let err = sample(&Cpu, &point, SampleRequest::Accepted(1000), 0, &|d| {
        seen.set(d)
    })
    .unwrap_err();
    assert!(matches!(err, Error::EmptySampleSet(_)), "{err}");
    assert!(
        seen.get() <= 1 << 23,
        "drew {} indices before refusing",
        seen.get()
    );
}
