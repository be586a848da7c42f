//! A whole on-policy rollout observed in one call, with exactly the meaning
//! of stepping through it (`docs/semantics.md` §9).
//!
//! The rollout is checked whole first; only then is it applied, as the
//! calls a vector wrapper stepping through it would make: one per stretch
//! of steps the contract lets one call cover.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::ops::Range;

use super::{max_trace, prior_trace, Bonuses, Engine, Matrices};
use crate::config::{Normalize, Scope};
use crate::error::{At, Error, Result};

/// Per-row flags of a rollout, with the shape the caller gave them.
#[derive(Debug, Clone, Copy)]
pub struct Flags<'a> {
    /// The shape as given; it must be `[steps, envs]`.
    pub shape: &'a [usize],
    /// One flag per row, step-major.
    pub values: &'a [bool],
}

/// Owned [`Flags`], as a transport decodes them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlagsBuf {
    /// The shape as given.
    pub shape: Vec<usize>,
    /// One flag per row, step-major.
    pub values: Vec<bool>,
}

impl FlagsBuf {
    /// The flags as [`Rollout`] takes them.
    pub fn as_flags(&self) -> Flags<'_> {
        Flags {
            shape: &self.shape,
            values: &self.values,
        }
    }
}

/// A rollout of a vector env: `steps × envs` transitions, step-major.
#[derive(Debug, Clone, Copy)]
pub struct Rollout<'a> {
    /// The embeddings' shape as given; it must be `[steps, envs, dim]`.
    pub shape: &'a [usize],
    /// `steps·envs·dim` values: row `t·envs + n` embeds the next
    /// observation of sub-env `n`'s transition at step `t`.
    pub rows: &'a [f64],
    /// Which rows are transitions; `None`: all. A row not observed is never
    /// read (it may hold anything) and gets zeros.
    pub observed: Option<Flags<'a>>,
    /// Which transitions end their episode; `None`: none.
    pub episode_ends: Option<Flags<'a>>,
    /// One id per sub-env; `None`: `0..envs`.
    pub env_ids: Option<&'a [u64]>,
}

/// The `[steps, envs, dim]` of a rollout's embeddings shape, or why it is
/// not one.
pub fn sides(shape: &[usize]) -> Result<[usize; 3]> {
    match *shape {
        [steps, envs, dim] => Ok([steps, envs, dim]),
        _ => Err(Error::Rollout(format!(
            "embeddings must be a (steps, envs, dim) array, got {} dimensions",
            shape.len()
        ))),
    }
}

/// A rollout that passed every check, in the form it is applied in.
struct Plan<'a> {
    steps: usize,
    envs: usize,
    ids: Cow<'a, [u64]>,
    /// Flat indices (`t·envs + n`) of the observed rows, ascending.
    picked: Vec<usize>,
    /// The observed rows, in `picked` order.
    rows: Cow<'a, [f64]>,
    /// Whether each row ends its episode (and is observed).
    ends: Vec<bool>,
}

impl Engine {
    /// Observes a whole rollout: every row gets exactly the bonus stepping
    /// through the rollout with [`Engine::observe`] and
    /// [`Engine::end_episodes`] would give it, and the run ends in the same
    /// state. The rollout is checked whole first: on error nothing changes.
    /// Results are `steps·envs` long, zero where a row is not observed.
    pub fn observe_rollout(&mut self, rollout: &Rollout) -> Result<Bonuses> {
        let plan = self.check_rollout(rollout)?;
        let size = plan.steps * plan.envs;
        let mut out = Bonuses {
            variance: vec![0.0; size],
            bonus: vec![0.0; size],
            reward: vec![0.0; size],
        };
        let dim = self.config.dim;
        for steps in self.calls(&plan) {
            // The observed rows of these steps: a stretch of `picked`.
            let first = plan
                .picked
                .partition_point(|&i| i < steps.start * plan.envs);
            let last = plan.picked.partition_point(|&i| i < steps.end * plan.envs);
            if first == last {
                continue; // nothing observed, so no episode ends either
            }
            let members = &plan.picked[first..last];
            let ids: Option<Vec<u64>> = (self.config.scope == Scope::Episode)
                .then(|| members.iter().map(|&i| plan.ids[i % plan.envs]).collect());
            // One call per step as far as the moments and the last batch go.
            let calls: Vec<usize> = steps
                .clone()
                .map(|t| {
                    let row = |k: usize| plan.picked.partition_point(|&i| i < k * plan.envs);
                    row(t + 1) - row(t)
                })
                .filter(|&size| size > 0)
                .collect();
            let got = self.apply(&plan.rows[first * dim..last * dim], ids.as_deref(), &calls);
            for (k, &i) in members.iter().enumerate() {
                out.variance[i] = got.variance[k];
                out.bonus[i] = got.bonus[k];
                out.reward[i] = got.reward[k];
            }
            let end_step = steps.end - 1;
            let finished: Vec<u64> = (0..plan.envs)
                .filter(|&n| plan.ends[end_step * plan.envs + n])
                .map(|n| plan.ids[n])
                .collect();
            self.end_episodes(&finished);
        }
        Ok(out)
    }

    /// Every check of a rollout, before anything changes.
    fn check_rollout<'a>(&self, rollout: &Rollout<'a>) -> Result<Plan<'a>> {
        let dim = self.config.dim;
        let [steps, envs, row_len] = sides(rollout.shape)?;
        if row_len != dim {
            return Err(Error::WrongDim {
                expected: dim,
                got: row_len,
            });
        }
        let size = steps
            .checked_mul(envs)
            .filter(|size| size.checked_mul(dim) == Some(rollout.rows.len()));
        let Some(size) = size else {
            return Err(Error::Rollout(format!(
                "shape ({steps}, {envs}, {dim}) does not match {} values",
                rollout.rows.len()
            )));
        };
        if size == 0 {
            return Err(Error::EmptyBatch);
        }
        let flags = |name: &str, flags: Option<Flags>, default: bool| match flags {
            None => Ok(vec![default; size]),
            Some(f) if f.shape == [steps, envs] && f.values.len() == size => Ok(f.values.to_vec()),
            Some(f) => Err(Error::Rollout(format!(
                "{name} must have the rollout's shape (steps, envs) = ({steps}, {envs}), got {:?}",
                f.shape
            ))),
        };
        let observed = flags("observed", rollout.observed, true)?;
        let mut ends = flags("episode_ends", rollout.episode_ends, false)?;
        for (end, &seen) in ends.iter_mut().zip(&observed) {
            *end &= seen;
        }
        let ids = match rollout.env_ids {
            Some(ids) if ids.len() != envs => {
                return Err(Error::EnvIds(format!(
                    "need one per sub-env ({envs}), got {}",
                    ids.len()
                )))
            }
            Some(ids) => Cow::Borrowed(ids),
            None => Cow::Owned((0..envs as u64).collect()),
        };
        let picked: Vec<usize> = (0..size).filter(|&i| observed[i]).collect();
        let rows = if picked.len() == size {
            Cow::Borrowed(rollout.rows)
        } else {
            Cow::Owned(
                picked
                    .iter()
                    .flat_map(|&i| &rollout.rows[i * dim..(i + 1) * dim])
                    .copied()
                    .collect(),
            )
        };
        let at = |k: usize| At::Step {
            step: picked[k] / envs,
            env: picked[k] % envs,
        };
        let norms = self.check_rows(&rows, at)?;
        let plan = Plan {
            steps,
            envs,
            ids,
            picked,
            rows,
            ends,
        };
        self.check_rollout_traces(&plan, &norms)?;
        self.check_row_count(norms.len())?;
        Ok(plan)
    }

    /// Checks that no matrix's trace passes [`max_trace`] at any point of
    /// the rollout, following each matrix through its episode ends.
    fn check_rollout_traces(&self, plan: &Plan, norms: &[f64]) -> Result<()> {
        let prior = prior_trace(self.config.dim, self.config.ridge);
        let limit = max_trace(self.config.precision);
        let mut traces: BTreeMap<u64, f64> = BTreeMap::new();
        let mut finished: Vec<u64> = Vec::new();
        let mut step = 0;
        for (k, &i) in plan.picked.iter().enumerate() {
            if i / plan.envs != step {
                // Episodes end after their step, as `end_episodes` after a call.
                for id in finished.drain(..) {
                    traces.insert(id, prior);
                }
                step = i / plan.envs;
            }
            let id = plan.ids[i % plan.envs];
            let key = if self.config.scope == Scope::Run {
                0
            } else {
                id
            };
            let trace = traces.entry(key).or_insert_with(|| match &self.matrices {
                Matrices::Run(cov) => cov.trace(),
                Matrices::Episode(envs) => envs.get(&id).map_or(prior, |cov| cov.trace()),
            });
            *trace += norms[k];
            if *trace > limit {
                let whose = match self.config.scope {
                    Scope::Run => "the run's matrix".to_string(),
                    Scope::Episode => format!("env {id}'s matrix"),
                };
                return Err(Error::Overflow {
                    reason: format!(
                        "{} would take the trace of {whose} to {:e}, over {limit:e}",
                        At::Step {
                            step,
                            env: i % plan.envs
                        },
                        *trace
                    ),
                });
            }
            if self.config.scope == Scope::Episode && plan.ends[i] {
                finished.push(id);
            }
        }
        Ok(())
    }

    /// The step ranges the rollout is applied in, each one pass over the
    /// matrices: with `std` one step each (a step's rewards use the moments
    /// of the steps before); in `episode` scope never across an episode end;
    /// otherwise the whole rollout.
    fn calls(&self, plan: &Plan) -> Vec<Range<usize>> {
        let steps = plan.steps;
        if self.config.normalize == Normalize::Std {
            return (0..steps).map(|t| t..t + 1).collect();
        }
        if self.config.scope == Scope::Run {
            return std::iter::once(0..steps).collect();
        }
        let mut calls = Vec::new();
        let mut start = 0;
        for t in 0..steps {
            let ends_here = plan.ends[t * plan.envs..(t + 1) * plan.envs]
                .iter()
                .any(|&e| e);
            if ends_here || t + 1 == steps {
                calls.push(start..t + 1);
                start = t + 1;
            }
        }
        calls
    }
}
