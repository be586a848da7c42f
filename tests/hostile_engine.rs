//! The engine under input chosen to break it: extreme finite rows and
//! crafted states. Each case once hung the engine or poisoned a run; each now
//! gets a stable error, leaves the state exactly as it was, and the run goes
//! on answering ordinary rows with finite bonuses.
//!
//! A hang is a failure here, not a stuck suite: each case runs on its own
//! thread and must answer within a generous deadline.

use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use litee::engine::{pending_capacity, MAX_TRACE};
use litee::state::STATE_VERSION;
use litee::{Config, Engine, Error, Form, Normalize, Scope};
use rmpv::Value;

/// Far beyond anything these cases need; only a hang reaches it.
const DEADLINE: Duration = Duration::from_secs(60);

fn within_deadline<T: Send + 'static>(work: impl FnOnce() -> T + Send + 'static) -> T {
    let (send, receive) = mpsc::channel();
    let worker = thread::spawn(move || {
        let _ = send.send(work());
    });
    match receive.recv_timeout(DEADLINE) {
        Ok(value) => value,
        Err(mpsc::RecvTimeoutError::Disconnected) => match worker.join() {
            Err(panic) => std::panic::resume_unwind(panic),
            Ok(()) => unreachable!("the worker sends before it ends"),
        },
        Err(mpsc::RecvTimeoutError::Timeout) => panic!("the engine did not answer: it hangs"),
    }
}

fn ordinary_rows(count: usize, dim: usize) -> Vec<f64> {
    (0..count * dim)
        .map(|i| ((i * 7919 % 1000) as f64 / 500.0) - 1.0)
        .collect()
}

/// Observes `rows` expecting an `overflow` refusal that changes nothing, then
/// checks the run still observes ordinary rows with finite results.
fn refused_then_fine(config: Config, before: usize, rows: Vec<f64>, ids: Option<Vec<u64>>) {
    within_deadline(move || {
        let dim = config.dim;
        let mut engine = Engine::new(config).unwrap();
        let warm_ids = ids.as_ref().map(|ids| vec![ids[0]; before]);
        engine
            .observe(&ordinary_rows(before, dim), warm_ids.as_deref())
            .unwrap();
        let state = engine.export().unwrap();
        let err = engine.observe(&rows, ids.as_deref()).unwrap_err();
        assert_eq!(err.code(), "overflow", "{err}");
        assert_eq!(
            engine.export().unwrap(),
            state,
            "a refused batch changed the state"
        );
        let count = 3 * pending_capacity(dim);
        let ids = ids.map(|ids| vec![ids[0]; count]);
        let out = engine
            .observe(&ordinary_rows(count, dim), ids.as_deref())
            .unwrap();
        for values in [&out.variance, &out.bonus, &out.reward] {
            assert!(values.iter().all(|v| v.is_finite()));
        }
    });
}

#[test]
fn huge_finite_rows_are_refused_and_the_run_goes_on() {
    for value in [1e200, 1.4e154, -1e300, 1e51] {
        refused_then_fine(Config::new(4), 5, vec![value; 8], None);
    }
}

#[test]
fn huge_rows_are_refused_in_episode_scope_and_for_quadratic_std_runs() {
    let config = Config {
        scope: Scope::Episode,
        form: Form::Quadratic,
        normalize: Normalize::Std,
        ..Config::new(4)
    };
    refused_then_fine(config, 5, vec![1e200; 8], Some(vec![3, 3]));
}

#[test]
fn a_small_ridge_lowers_the_row_limit() {
    // 1e-90 x 1e100 = 1e10: a row of squared norm 4e10 is over it.
    let config = Config {
        ridge: 1e-90,
        ..Config::new(4)
    };
    refused_then_fine(config, 1, vec![1e5; 4], None);
}

#[test]
fn rows_that_would_take_the_trace_past_its_limit_are_refused() {
    // With a ridge of 1e200 a row may be as large as 1e300 in squared norm,
    // so a few rows reach the trace limit.
    let config = Config {
        ridge: 1e200,
        ..Config::new(2)
    };
    let big = (MAX_TRACE / 4.0).sqrt();
    within_deadline(move || {
        let mut engine = Engine::new(config).unwrap();
        engine.observe(&[big, 0.0, 0.0, big], None).unwrap();
        let state = engine.export().unwrap();
        let err = engine
            .observe(&[big, 0.0, big, 0.0, big, 0.0], None)
            .unwrap_err();
        assert_eq!(err.code(), "overflow");
        assert!(
            err.to_string().contains("row 2 would take the trace"),
            "{err}"
        );
        assert_eq!(engine.export().unwrap(), state);
        let out = engine.observe(&[1e100, 1e100], None).unwrap();
        assert!(out.variance[0].is_finite() && out.variance[0] >= 0.0);
    });
}

/// The MessagePack value of a run's state, and its payload re-framed with a
/// correct checksum, as an attacker would.
fn state_value(engine: &Engine) -> Value {
    let bytes = engine.export().unwrap();
    rmpv::decode::read_value(&mut &bytes[12..]).unwrap()
}

fn framed(value: &Value) -> Vec<u8> {
    let mut payload = Vec::new();
    rmpv::encode::write_value(&mut payload, value).unwrap();
    let mut bytes = b"LITEE\0".to_vec();
    bytes.extend_from_slice(&STATE_VERSION.to_le_bytes());
    bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    bytes.extend_from_slice(&payload);
    bytes
}

/// Mutable access to a MessagePack array's items.
trait Items {
    fn items(&mut self) -> &mut Vec<Value>;
}

impl Items for Value {
    fn items(&mut self) -> &mut Vec<Value> {
        match self {
            Value::Array(items) => items,
            other => panic!("not an array: {other:?}"),
        }
    }
}

/// The run-scope covariance's fields: `[exact, factor, pending, solved, small]`.
fn covariance(value: &mut Value) -> &mut Vec<Value> {
    let matrices = &mut value.items()[1];
    let Value::Map(entries) = matrices else {
        panic!("matrices are not an enum map: {matrices:?}")
    };
    entries[0].1.items()
}

/// The entries of a serialised `DMatrix` (data, then its shape).
fn matrix_data(matrix: &mut Value) -> &mut Vec<Value> {
    matrix.items()[0].items()
}

fn set_diagonal(matrix: &mut Value, dim: usize, value: f64) {
    let data = matrix_data(matrix);
    for i in 0..dim {
        data[i * dim + i] = Value::F64(value);
    }
}

#[test]
fn the_untouched_state_round_trips_through_the_crafting_helpers() {
    // The helpers below are only evidence if re-framing a state unchanged
    // imports it.
    let mut engine = Engine::new(Config::new(4)).unwrap();
    engine.observe(&ordinary_rows(5, 4), None).unwrap();
    let bytes = framed(&state_value(&engine));
    assert_eq!(Engine::import(&bytes).unwrap(), engine);
}

#[test]
fn a_crafted_negative_anchor_is_refused_on_import() {
    let dim = 4;
    let engine = Engine::new(Config::new(dim)).unwrap();
    let mut value = state_value(&engine);
    set_diagonal(&mut covariance(&mut value)[0], dim, -1e6);
    let bytes = framed(&value);
    let err = within_deadline(move || Engine::import(&bytes).unwrap_err());
    assert_eq!(err.code(), "invalid_state");
    assert!(err.to_string().contains("below the ridge"), "{err}");
}

#[test]
fn a_crafted_anchor_that_is_not_positive_definite_is_refused() {
    // Diagonal at the ridge, every off-diagonal entry 10: indefinite, with a
    // factor copied from a real run so only the factorisation check catches it.
    let dim = 4;
    let engine = Engine::new(Config::new(dim)).unwrap();
    let mut value = state_value(&engine);
    let data = matrix_data(&mut covariance(&mut value)[0]);
    for i in 0..dim {
        for j in 0..dim {
            if i != j {
                data[j * dim + i] = Value::F64(10.0);
            }
        }
    }
    let bytes = framed(&value);
    let err = within_deadline(move || Engine::import(&bytes).unwrap_err());
    assert!(err.to_string().contains("not the factorisation"), "{err}");
}

#[test]
fn crafted_pending_rows_or_huge_entries_are_refused() {
    let dim = 4;
    let mut engine = Engine::new(Config::new(dim)).unwrap();
    engine.observe(&ordinary_rows(3, dim), None).unwrap();
    // A pending row changed without its solved row.
    let mut value = state_value(&engine);
    let pending = covariance(&mut value)[2].items();
    pending[0] = Value::F64(0.123);
    let err = Engine::import(&framed(&value)).unwrap_err();
    assert!(err.to_string().contains("do not match"), "{err}");
    // An anchor entry past the trace limit.
    let mut value = state_value(&engine);
    matrix_data(&mut covariance(&mut value)[0])[1] = Value::F64(1e300);
    let err = Engine::import(&framed(&value)).unwrap_err();
    assert!(err.to_string().contains("entry over"), "{err}");
}

#[test]
fn crafted_moments_out_of_range_are_refused() {
    let mut engine = Engine::new(Config::new(2)).unwrap();
    engine.observe(&[0.5, 0.5], None).unwrap();
    let mut value = state_value(&engine);
    value.items()[2].items()[1] = Value::F64(1e300);
    let err = Engine::import(&framed(&value)).unwrap_err();
    assert!(err.to_string().contains("moments"), "{err}");
}

#[test]
fn the_row_counter_never_wraps() {
    let mut engine = Engine::new(Config::new(2)).unwrap();
    engine.observe(&[0.5, 0.5], None).unwrap();
    let mut value = state_value(&engine);
    value.items()[5] = Value::from(u64::MAX);
    let mut engine = Engine::import(&framed(&value)).unwrap();
    let state = engine.export().unwrap();
    let err = engine.observe(&[0.5, 0.5], None).unwrap_err();
    assert_eq!(
        err,
        Error::Overflow {
            reason: "the run's row counter would pass 2^64".into()
        }
    );
    assert_eq!(engine.export().unwrap(), state);
}

#[test]
fn alpha_is_bounded_so_rewards_stay_finite() {
    let config = Config {
        alpha: 1e200,
        ..Config::new(2)
    };
    assert_eq!(Engine::new(config).unwrap_err().code(), "invalid_config");
}
