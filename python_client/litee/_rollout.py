"""A whole on-policy rollout observed at once, with the meaning of stepping through it.

On-policy agents (PPO, A2C) collect a rollout of T steps from N sub-envs
and only then learn from it, so the bonus can wait until the rollout is
complete. `observe_rollout` splits the rollout into as few engine calls as
the contract allows and gives every row the bonus it would have had from a
`VectorLiteeBonus` stepping through the same rollout:

- rows are applied step by step, sub-env by sub-env (step-major order);
- in "episode" scope a sub-env's matrix is reset after the step that ends its
  episode, so a call never spans an episode end;
- with normalize="std" the running moments are merged once per call (the
  contract's rule), so each step is its own call.

This module only orders calls; every number comes from the engine.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from litee._arrays import as_ids, as_rows
from litee._engine import LiteeError

if TYPE_CHECKING:
    from litee._bonus import Bonus


def _mask(name: str, value: Any, shape: tuple[int, int], default: bool) -> np.ndarray:
    if value is None:
        return np.full(shape, default)
    mask = np.asarray(value)
    if mask.shape != shape:
        raise LiteeError(f"{name}: must have the rollout's shape (steps, envs) = {shape}, got {mask.shape}")
    return mask.astype(bool, copy=False)


def _segments(config: dict[str, Any], observed: np.ndarray, ends: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) step ranges that one engine call each may cover."""
    steps = observed.shape[0]
    if config["normalize"] == "std":
        return [(t, t + 1) for t in range(steps)]
    if config["scope"] == "episode":
        cuts = np.flatnonzero((ends & observed).any(axis=1)) + 1
        bounds = [0, *cuts.tolist()]
        if bounds[-1] != steps:
            bounds.append(steps)
        return list(zip(bounds[:-1], bounds[1:]))
    return [(0, steps)]


def observe_rollout(
    bonus: Bonus, embeddings: Any, observed: Any = None, episode_ends: Any = None, env_ids: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The work of `Bonus.observe_rollout`: variance, bonus and reward, each (steps, envs)."""
    rows = as_rows(embeddings)
    if rows.ndim != 3:
        raise LiteeError(f"embeddings: must be a (steps, envs, dim) array, got shape {rows.shape}")
    steps, envs, dim = rows.shape
    observed = _mask("observed", observed, (steps, envs), True)
    ends = _mask("episode_ends", episode_ends, (steps, envs), False)
    ids = np.arange(envs, dtype=np.uint64) if env_ids is None else as_ids(env_ids)
    if ids.shape != (envs,):
        raise LiteeError(f"env ids: need one per sub-env ({envs}), got shape {ids.shape}")

    config = bonus.config
    segments = _segments(config, observed, ends)
    if len(segments) > 1:
        # Several calls: check everything first, so that a rejected rollout changes nothing.
        if dim != config["dim"]:
            raise LiteeError(f"wrong embedding length: expected rows of {config['dim']} values, got {dim}")
        bad = ~np.isfinite(rows) & observed[..., None]
        if bad.any():
            t, n, column = np.argwhere(bad)[0]
            raise LiteeError(f"non-finite value {rows[t, n, column]} at step {t}, env {n}, column {column}")

    flat_rows = rows.reshape(steps * envs, dim)
    flat_observed = observed.reshape(-1)
    flat_ids = np.tile(ids, steps)
    columns = [np.zeros(steps * envs) for _ in range(3)]
    episodic = config["scope"] == "episode"
    for start, stop in segments:
        span = slice(start * envs, stop * envs)
        if flat_observed[span].all():  # the usual case: a plain slice, no gathering
            picked = span
        else:
            picked = span.start + np.flatnonzero(flat_observed[span])
            if picked.size == 0:
                continue  # nothing observed, so no episode ends either
        results = bonus.observe(flat_rows[picked], flat_ids[picked])
        for column, values in zip(columns, results):
            column[picked] = values
        finished = ends[stop - 1] & observed[stop - 1]
        if episodic and finished.any():
            bonus.end_episodes(ids[finished])
    return tuple(column.reshape(steps, envs) for column in columns)
