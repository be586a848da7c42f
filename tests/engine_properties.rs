//! Property tests of the engine's contract-level guarantees.

use litee::{Config, Engine, Error, Mode, Normalize, Scope};
use proptest::prelude::*;

fn config(dim: usize, ts: bool, episode: bool) -> Config {
    Config {
        mode: if ts { Mode::Ts } else { Mode::Ucb },
        scope: if episode { Scope::Episode } else { Scope::Run },
        normalize: Normalize::Std,
        seed: 17,
        ..Config::new(dim)
    }
}

/// Rows of `dim` values in [-2, 2], with env ids in 0..3.
fn batch(dim: usize, max_rows: usize) -> impl Strategy<Value = (Vec<f64>, Vec<u64>)> {
    (1..=max_rows).prop_flat_map(move |rows| {
        (
            prop::collection::vec(-2.0f64..2.0, rows * dim),
            prop::collection::vec(0u64..3, rows),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Observing a batch at once or row by row gives the same bits: every
    /// row's arithmetic is independent of how the caller batched.
    #[test]
    fn batched_equals_row_by_row(
        dim in 1usize..24,
        ts: bool,
        episode: bool,
        seed_rows in batch(24, 150),
    ) {
        let (values, ids) = seed_rows;
        let count = values.len() / 24;
        let rows: Vec<f64> = values.chunks(24).flat_map(|r| r[..dim].iter().copied()).collect();
        let cfg = config(dim, ts, episode);
        let mut whole = Engine::new(cfg.clone()).unwrap();
        let mut single = Engine::new(cfg).unwrap();
        let all = whole.observe(&rows, Some(&ids)).unwrap();
        for i in 0..count {
            let one = single.observe(&rows[i * dim..(i + 1) * dim], Some(&ids[i..=i])).unwrap();
            prop_assert_eq!(one.variance[0].to_bits(), all.variance[i].to_bits());
            prop_assert_eq!(one.bonus[0].to_bits(), all.bonus[i].to_bits());
        }
    }

    /// Export then import continues bit-identically, with every part of the
    /// state (pending rows, per-env matrices, moments, streams) restored.
    #[test]
    fn export_import_is_bit_identical(
        dim in 1usize..12,
        ts: bool,
        episode: bool,
        before in batch(12, 200),
        after in batch(12, 100),
    ) {
        let trim = |v: &[f64]| -> Vec<f64> { v.chunks(12).flat_map(|r| r[..dim].iter().copied()).collect() };
        let mut original = Engine::new(config(dim, ts, episode)).unwrap();
        original.observe(&trim(&before.0), Some(&before.1)).unwrap();
        let mut restored = Engine::import(&original.export().unwrap()).unwrap();
        prop_assert_eq!(&restored, &original);
        let a = original.observe(&trim(&after.0), Some(&after.1)).unwrap();
        let b = restored.observe(&trim(&after.0), Some(&after.1)).unwrap();
        prop_assert_eq!(a, b);
        prop_assert_eq!(original.export().unwrap(), restored.export().unwrap());
    }

    /// A rejected batch changes nothing, whatever the state before.
    #[test]
    fn rejected_batches_leave_state_unchanged(
        episode: bool,
        history in batch(4, 100),
        bad_row in 0usize..5,
        bad_col in 0usize..4,
        bad_value in prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY]),
    ) {
        let mut engine = Engine::new(config(4, true, episode)).unwrap();
        engine.observe(&history.0, Some(&history.1)).unwrap();
        let before = engine.export().unwrap();
        let mut rows = vec![0.5; 5 * 4];
        rows[bad_row * 4 + bad_col] = bad_value;
        let ids = [0u64; 5];
        let non_finite = engine.observe(&rows, Some(&ids)).unwrap_err();
        prop_assert!(
            matches!(non_finite, Error::NonFinite { row, column, .. } if row == bad_row && column == bad_col),
            "{:?}", non_finite
        );
        prop_assert_eq!(engine.observe(&rows[..7], Some(&ids)).unwrap_err().code(), "wrong_dim");
        prop_assert_eq!(engine.observe(&[], Some(&[])).unwrap_err(), Error::EmptyBatch);
        prop_assert_eq!(engine.observe(&[1.0; 8], Some(&ids)).unwrap_err().code(), "bad_env_ids");
        prop_assert_eq!(engine.export().unwrap(), before);
    }

    /// Damaged state bytes are refused with an error, never a panic.
    #[test]
    fn damaged_state_is_refused(
        history in batch(3, 80),
        cut in 0usize..4000,
        flip in 0usize..4000,
        bit in 0u8..8,
    ) {
        let mut engine = Engine::new(config(3, true, true)).unwrap();
        engine.observe(&history.0, Some(&history.1)).unwrap();
        let bytes = engine.export().unwrap();
        let truncated = &bytes[..cut.min(bytes.len() - 1)];
        prop_assert!(Engine::import(truncated).is_err());
        let mut flipped = bytes.clone();
        let at = flip % flipped.len();
        flipped[at] ^= 1 << bit;
        prop_assert!(Engine::import(&flipped).is_err());
    }
}

#[test]
fn a_fresh_engine_gives_norm_over_ridge() {
    let mut engine = Engine::new(Config {
        ridge: 4.0,
        ..Config::new(2)
    })
    .unwrap();
    let out = engine.observe(&[3.0, 4.0], None).unwrap();
    assert_eq!(out.variance, vec![25.0 / 4.0]);
    assert_eq!(out.bonus, vec![2.5]);
    assert_eq!(out.reward, vec![0.25]);
}

#[test]
fn bad_configs_name_the_field() {
    for (cfg, field) in [
        (Config::new(0), "dim"),
        (
            Config {
                ridge: -1.0,
                ..Config::new(2)
            },
            "ridge",
        ),
        (
            Config {
                alpha: f64::INFINITY,
                ..Config::new(2)
            },
            "alpha",
        ),
    ] {
        match Engine::new(cfg) {
            Err(Error::InvalidConfig { field: got, .. }) => assert_eq!(got, field),
            other => panic!("expected an invalid {field}, got {other:?}"),
        }
    }
    let err = "sideways".parse::<Scope>().unwrap_err();
    assert_eq!(
        err.to_string(),
        "invalid config: scope must be one of run, episode, got \"sideways\""
    );
}
