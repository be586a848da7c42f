//! The in-process transport: pyo3 bindings of [`Engine`] as `litee._engine`,
//! and `serve`, the `litee-server` entry point for `python -m litee serve`.
//!
//! Thin by design: arrays in, arrays out, engine errors raised as
//! `litee.LiteeError` (a `ValueError`). The GIL is released while the engine
//! computes, and a mutex makes one engine safe to share between threads.

use std::sync::{Mutex, MutexGuard};

use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use crate::{Bonuses, Config, Engine, Error, FlagsBuf, Rollout};

create_exception!(
    _engine,
    LiteeError,
    PyValueError,
    "Invalid input or state; nothing was changed."
);

fn to_py_err(error: Error) -> PyErr {
    LiteeError::new_err(error.to_string())
}

/// A batch's values as `f64`, borrowed when the caller's array allows.
enum Rows<'py> {
    Borrowed(PyReadonlyArrayDyn<'py, f64>),
    Owned(Vec<f64>),
}

impl Rows<'_> {
    fn as_slice(&self) -> &[f64] {
        match self {
            // `as_slice` succeeds for C-contiguous arrays, checked on creation.
            Rows::Borrowed(array) => array.as_slice().unwrap_or(&[]),
            Rows::Owned(values) => values,
        }
    }
}

/// Reads a float32/float64 array of any shape as `f64`, with its shape.
fn read_values<'py>(array: &Bound<'py, PyAny>) -> PyResult<(Rows<'py>, Vec<usize>)> {
    if let Ok(array) = array.extract::<PyReadonlyArrayDyn<'py, f64>>() {
        let shape = array.shape().to_vec();
        if array.is_c_contiguous() {
            return Ok((Rows::Borrowed(array), shape));
        }
        return Ok((
            Rows::Owned(array.as_array().iter().copied().collect()),
            shape,
        ));
    }
    if let Ok(array) = array.extract::<PyReadonlyArrayDyn<'py, f32>>() {
        let values = array.as_array().iter().map(|&v| f64::from(v)).collect();
        return Ok((Rows::Owned(values), array.shape().to_vec()));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(
        "embeddings must be a float32 or float64 numpy array",
    ))
}

/// A bool array's values, row-major, with its shape.
fn read_flags(flags: Option<PyReadonlyArrayDyn<'_, bool>>) -> Option<FlagsBuf> {
    flags.map(|f| FlagsBuf {
        shape: f.shape().to_vec(),
        values: f.as_array().iter().copied().collect(),
    })
}

/// Reads a `(B, d)` or `(d,)` float32/float64 array, checking its shape.
fn read_rows<'py>(embeddings: &Bound<'py, PyAny>, dim: usize) -> PyResult<Rows<'py>> {
    let shape_ok = |shape: &[usize]| -> PyResult<()> {
        match shape {
            [] => Err(LiteeError::new_err(
                "embeddings must be 1-D (d,) or 2-D (B, d), got a scalar",
            )),
            [d] | [_, d] if *d != dim => Err(to_py_err(Error::WrongDim {
                expected: dim,
                got: *d,
            })),
            [_] | [_, _] => Ok(()),
            other => Err(LiteeError::new_err(format!(
                "embeddings must be 1-D (d,) or 2-D (B, d), got {} dimensions",
                other.len()
            ))),
        }
    };
    if let Ok(array) = embeddings.extract::<PyReadonlyArrayDyn<'py, f64>>() {
        shape_ok(array.shape())?;
        if array.is_c_contiguous() {
            return Ok(Rows::Borrowed(array));
        }
        return Ok(Rows::Owned(array.as_array().iter().copied().collect()));
    }
    if let Ok(array) = embeddings.extract::<PyReadonlyArrayDyn<'py, f32>>() {
        shape_ok(array.shape())?;
        return Ok(Rows::Owned(
            array.as_array().iter().map(|&v| f64::from(v)).collect(),
        ));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(
        "embeddings must be a float32 or float64 numpy array",
    ))
}

/// One run of the Litee bonus engine, in-process.
#[pyclass(name = "Engine", module = "litee._engine", frozen)]
struct PyEngine {
    engine: Mutex<Engine>,
}

impl PyEngine {
    fn lock(&self) -> MutexGuard<'_, Engine> {
        // The engine never panics mid-update, so a poisoned lock still guards
        // consistent state.
        self.engine
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn run_batch<'py>(
        &self,
        py: Python<'py>,
        embeddings: &Bound<'py, PyAny>,
        env_ids: Option<PyReadonlyArray1<'py, u64>>,
        update: bool,
    ) -> PyResult<BonusArrays<'py>> {
        let dim = self.lock().config().dim;
        let rows = read_rows(embeddings, dim)?;
        let ids = env_ids.as_ref().map(|ids| ids.as_slice()).transpose()?;
        let values = rows.as_slice();
        let result = py.detach(|| {
            let mut engine = self.lock();
            if update {
                engine.observe(values, ids)
            } else {
                engine.query(values, ids)
            }
        });
        let Bonuses {
            variance,
            bonus,
            reward,
        } = result.map_err(to_py_err)?;
        Ok((
            PyArray1::from_vec(py, variance),
            PyArray1::from_vec(py, bonus),
            PyArray1::from_vec(py, reward),
        ))
    }
}

type BonusArrays2<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
);

type BonusArrays<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
);

#[pymethods]
impl PyEngine {
    #[new]
    #[pyo3(signature = (dim, ridge, alpha, mode, scope, form, normalize, seed))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        dim: usize,
        ridge: f64,
        alpha: f64,
        mode: &str,
        scope: &str,
        form: &str,
        normalize: &str,
        seed: u64,
    ) -> PyResult<Self> {
        let config = Config {
            dim,
            ridge,
            alpha,
            mode: mode.parse().map_err(to_py_err)?,
            scope: scope.parse().map_err(to_py_err)?,
            form: form.parse().map_err(to_py_err)?,
            normalize: normalize.parse().map_err(to_py_err)?,
            seed,
        };
        let engine = Engine::new(config).map_err(to_py_err)?;
        Ok(PyEngine {
            engine: Mutex::new(engine),
        })
    }

    /// Observes a batch in order; returns (variance, bonus, reward) arrays.
    #[pyo3(signature = (embeddings, env_ids=None))]
    fn observe<'py>(
        &self,
        py: Python<'py>,
        embeddings: &Bound<'py, PyAny>,
        env_ids: Option<PyReadonlyArray1<'py, u64>>,
    ) -> PyResult<BonusArrays<'py>> {
        self.run_batch(py, embeddings, env_ids, true)
    }

    /// Bonuses against the current state, changing nothing.
    #[pyo3(signature = (embeddings, env_ids=None))]
    fn query<'py>(
        &self,
        py: Python<'py>,
        embeddings: &Bound<'py, PyAny>,
        env_ids: Option<PyReadonlyArray1<'py, u64>>,
    ) -> PyResult<BonusArrays<'py>> {
        self.run_batch(py, embeddings, env_ids, false)
    }

    /// Observes a whole (steps, envs, d) rollout as if stepped through;
    /// returns (variance, bonus, reward) arrays of shape (steps, envs).
    #[pyo3(signature = (embeddings, observed=None, episode_ends=None, env_ids=None))]
    fn observe_rollout<'py>(
        &self,
        py: Python<'py>,
        embeddings: &Bound<'py, PyAny>,
        observed: Option<PyReadonlyArrayDyn<'py, bool>>,
        episode_ends: Option<PyReadonlyArrayDyn<'py, bool>>,
        env_ids: Option<PyReadonlyArray1<'py, u64>>,
    ) -> PyResult<BonusArrays2<'py>> {
        let (rows, shape) = read_values(embeddings)?;
        let (observed, episode_ends) = (read_flags(observed), read_flags(episode_ends));
        let ids = env_ids.as_ref().map(|ids| ids.as_slice()).transpose()?;
        let rollout = Rollout {
            shape: &shape,
            rows: rows.as_slice(),
            observed: observed.as_ref().map(FlagsBuf::as_flags),
            episode_ends: episode_ends.as_ref().map(FlagsBuf::as_flags),
            env_ids: ids,
        };
        let result = py.detach(|| self.lock().observe_rollout(&rollout));
        let out = result.map_err(to_py_err)?;
        let grid = [shape[0], shape[1]];
        Ok((
            PyArray1::from_vec(py, out.variance).reshape(grid)?,
            PyArray1::from_vec(py, out.bonus).reshape(grid)?,
            PyArray1::from_vec(py, out.reward).reshape(grid)?,
        ))
    }

    /// Ends the episodes of these env ids (`episode` scope).
    fn end_episodes(&self, env_ids: PyReadonlyArray1<'_, u64>) -> PyResult<()> {
        self.lock().end_episodes(env_ids.as_slice()?);
        Ok(())
    }

    /// The run's config as a dict.
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let engine = self.lock();
        let c = engine.config();
        let dict = PyDict::new(py);
        dict.set_item("dim", c.dim)?;
        dict.set_item("ridge", c.ridge)?;
        dict.set_item("alpha", c.alpha)?;
        dict.set_item("mode", c.mode.as_str())?;
        dict.set_item("scope", c.scope.as_str())?;
        dict.set_item("form", c.form.as_str())?;
        dict.set_item("normalize", c.normalize.as_str())?;
        dict.set_item("seed", c.seed)?;
        Ok(dict)
    }

    /// Rows seen, live matrices and the last batch's figures, as a dict.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.lock().stats();
        let dict = PyDict::new(py);
        dict.set_item("rows", s.rows)?;
        dict.set_item("matrices", s.matrices)?;
        dict.set_item("bonus_std", s.bonus_std)?;
        dict.set_item("last_mean_bonus", s.last_mean_bonus)?;
        dict.set_item("last_max_bonus", s.last_max_bonus)?;
        dict.set_item("last_mean_reward", s.last_mean_reward)?;
        dict.set_item("bytes", s.bytes)?;
        Ok(dict)
    }

    /// The whole state as versioned bytes.
    fn export_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = py.detach(|| self.lock().export()).map_err(to_py_err)?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Replaces the whole state with exported bytes; on error nothing changes.
    fn import_state(&self, py: Python<'_>, state: &[u8]) -> PyResult<()> {
        let engine = py.detach(|| Engine::import(state)).map_err(to_py_err)?;
        *self.lock() = engine;
        Ok(())
    }
}

/// Runs `litee-server` with these command-line arguments (without the
/// program name) until SIGTERM or SIGINT; returns its exit code.
#[pyfunction]
fn serve(py: Python<'_>, args: Vec<String>) -> i32 {
    let argv: Vec<String> = std::iter::once("litee-server".to_string())
        .chain(args)
        .collect();
    py.detach(|| crate::server::main(argv))
}

/// The native half of the `litee` package.
#[pymodule]
fn _engine(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEngine>()?;
    m.add_function(wrap_pyfunction!(serve, m)?)?;
    m.add("LiteeError", m.py().get_type::<LiteeError>())?;
    m.add("STATE_VERSION", crate::state::STATE_VERSION)?;
    Ok(())
}
