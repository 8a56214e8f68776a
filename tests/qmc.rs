//! Halton sequence: known values, exactness for large indices, and invariants.

use bkde::sampling::qmc::{radical_inverse, Halton, PRIMES};
use proptest::prelude::*;

#[test]
fn first_five_2d_points_are_the_textbook_values() {
    let h = Halton::new(2).unwrap();
    let pts = h.points(0, 5).unwrap();
    let expected = [
        0.0,
        0.0,
        1.0 / 2.0,
        1.0 / 3.0,
        1.0 / 4.0,
        2.0 / 3.0,
        3.0 / 4.0,
        1.0 / 9.0,
        1.0 / 8.0,
        4.0 / 9.0,
    ];
    // Each value is a single correctly rounded division, so equality is exact.
    assert_eq!(pts, expected);
}

/// Exact radical inverse as a rational `num / den` (u128, no rounding).
fn exact(index: u64, base: u32) -> (u128, u128) {
    let b = u128::from(base);
    let (mut i, mut num, mut den) = (u128::from(index), 0u128, 1u128);
    while i > 0 {
        num = num * b + i % b;
        den *= b;
        i /= b;
    }
    (num, den)
}

/// Checks that `f` is the f64 nearest to `num / den`: `|f - num/den| <= ulp(f) / 2`, in
/// exact integer arithmetic (`f = m 2^-s`, so the test is `|m den - num 2^s| <= den 2^s ulp/2`).
fn is_correctly_rounded(f: f64, num: u128, den: u128) -> bool {
    if num == 0 {
        return f == 0.0;
    }
    let bits = f.to_bits();
    let exp = ((bits >> 52) & 0x7ff) as i32;
    let m = u128::from((bits & ((1 << 52) - 1)) | (1 << 52));
    // f = m * 2^(exp - 1075) with exp - 1075 < 0 for f in (0, 1).
    let s = (1075 - exp) as u32;
    let lhs = m * den;
    let rhs = num
        .checked_shl(s)
        .filter(|_| s < 128 - 40)
        .expect("index chosen small enough");
    let diff = lhs.abs_diff(rhs);
    // ulp(f) = 2^-s, so den * 2^s * ulp / 2 = den / 2.
    2 * diff <= den
}

#[test]
fn radical_inverse_is_correctly_rounded_up_to_2_pow_32_and_beyond() {
    let indices = [
        1u64,
        12_345,
        (1 << 31) - 1,
        1 << 31,
        (1 << 32) - 1,
        1 << 32,
        4_294_967_311,
        (1 << 40) + 987_654_321,
    ];
    for &i in &indices {
        for &b in &PRIMES[..6] {
            let (num, den) = exact(i, b);
            let f = radical_inverse(i, b);
            assert!(
                is_correctly_rounded(f, num, den),
                "phi_{b}({i}) = {f:e} is not the nearest f64 to {num}/{den}"
            );
        }
    }
}

#[test]
fn fill_is_bit_identical_to_point_across_chunk_boundaries() {
    let h = Halton::new(6).unwrap();
    let start = (1u64 << 32) - 5000;
    let pts = h.points(start, 10_000).unwrap();
    let mut p = [0.0; 6];
    for (k, row) in pts.chunks_exact(6).enumerate() {
        h.point(start + k as u64, &mut p).unwrap();
        assert_eq!(row, p, "index {}", start + k as u64);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn points_lie_in_the_half_open_unit_cube(start in 0u64..(1 << 48), dim in 1usize..=32) {
        let h = Halton::new(dim).unwrap();
        let pts = h.points(start, 64).unwrap();
        prop_assert!(pts.iter().all(|&v| (0.0..1.0).contains(&v)));
    }
}

#[test]
fn base_b_points_stratify() {
    // The first b^k points of the base-b radical inverse are exactly {j / b^k}: one per cell.
    for &b in &PRIMES[..3] {
        for k in 1..=5 {
            let n = u64::from(b.pow(k));
            let mut seen = vec![false; n as usize];
            for i in 0..n {
                let cell = (radical_inverse(i, b) * n as f64).round() as usize;
                assert!(!seen[cell], "b={b} k={k} i={i}");
                seen[cell] = true;
            }
        }
    }
}
