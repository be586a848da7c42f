"""Gymnasium wrappers that add the Litee bonus to an env's rewards.

Both wrappers take the agent's critic-embedding function, `embed_fn`, and
call it on each transition's next observation: one observation for
`LiteeBonus`, the whole batch (one call per step) for `VectorLiteeBonus`.
The reward becomes `r + alpha * bonus`; `info["litee_bonus"]` holds the added
amount and `info["extrinsic_reward"]` the env's own reward.

    env = LiteeBonus(gym.make("Swimmer-v5"), embed_fn, litee.Bonus(dim=64))

With `bonus=None` a `litee.Bonus` is made on the first step, its `dim` taken
from the first embedding and every other setting from `**config`.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

from litee._bonus import Bonus

EmbedFn = Callable[[Any], Any]


class _BonusHolder:
    """The Bonus a wrapper uses, made from the first embedding if not given."""

    def __init__(self, bonus: Bonus | None, config: dict[str, Any]) -> None:
        if bonus is not None and config:
            raise TypeError(f"pass either a Bonus or its config, not both (got {sorted(config)})")
        self.bonus = bonus
        self._config = config

    def get(self, embeddings: np.ndarray) -> Bonus:
        if self.bonus is None:
            self.bonus = Bonus(dim=int(embeddings.shape[-1]), **self._config)
        return self.bonus


def _embed(embed_fn: EmbedFn, obs: Any, head: Any) -> np.ndarray:
    embeddings = embed_fn(obs)
    if head is not None:  # Litee+: the bonus sees W_u phi
        return np.asarray(head.bonus_embedding(embeddings))
    if hasattr(embeddings, "detach"):  # a torch tensor
        embeddings = embeddings.detach().cpu().numpy()
    return np.asarray(embeddings)


def _observe_step(
    bonus: Bonus, rows: np.ndarray, ends: Any, ids: np.ndarray, observed: np.ndarray | None = None
) -> np.ndarray:
    """Observes one step of n envs (`rows`, shape (n, d)) and ends the episodes `ends` marks, as a
    one-step `observe_rollout`: one call, so one message to a server. Returns the n reward deltas,
    zero where `observed` is False."""
    flags = None if observed is None else observed[None]
    return bonus.observe_rollout(rows[None], flags, np.asarray(ends, dtype=bool)[None], ids).reward[0]


class LiteeBonus(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds the Litee bonus of each transition's next observation to the reward.

    Args:
        env: the env to wrap.
        embed_fn: maps one observation to its critic embedding, shape (d,).
        bonus: the `litee.Bonus` to use; None to make one on the first step.
        update: False for evaluation: bonuses are queried, nothing is learned.
        head: a Litee+ `litee.torch.InverseDynamicsHead`; the bonus is then
            computed on its projection of each embedding.
        **config: settings of the Bonus made when `bonus` is None.

    In "episode" scope the env has id 0 and its matrix is reset at every
    episode end.
    """

    def __init__(
        self,
        env: gym.Env,
        embed_fn: EmbedFn,
        bonus: Bonus | None = None,
        *,
        update: bool = True,
        head: Any = None,
        **config: Any,
    ) -> None:
        self._holder = _BonusHolder(bonus, config)
        gym.utils.RecordConstructorArgs.__init__(
            self, embed_fn=embed_fn, bonus=bonus, update=update, head=head, **config
        )
        gym.Wrapper.__init__(self, env)
        self.embed_fn = embed_fn
        self.update = update
        self.head = head

    @property
    def bonus(self) -> Bonus | None:
        """The Bonus in use (None until the first step when made lazily)."""
        return self._holder.bonus

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        # An evaluation wrapper (update=False) leaves every state alone, even
        # when it shares a training Bonus whose env 0 is mid-episode.
        if self._holder.bonus is not None and self.update:
            self._holder.bonus.end_episodes([0])
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        embedding = _embed(self.embed_fn, obs, self.head)
        bonus = self._holder.get(embedding)
        ids = np.zeros(1, dtype=np.uint64)
        rows = embedding.reshape(1, -1)
        if self.update:
            delta = float(_observe_step(bonus, rows, [terminated or truncated], ids)[0])
        else:
            delta = float(bonus.query(rows, ids).reward[0])
        info = dict(info)
        info["extrinsic_reward"] = reward
        info["litee_bonus"] = delta
        return obs, float(reward) + delta, terminated, truncated, info


def _replace_rows(batch: Any, rows: np.ndarray, replacements: Any) -> Any:
    """`batch` with `rows` taken from `replacements`, for arrays and dicts of them."""
    if isinstance(batch, dict):
        return {key: _replace_rows(batch[key], rows, replacements[key]) for key in batch}
    if isinstance(batch, tuple):
        return tuple(_replace_rows(b, rows, r) for b, r in zip(batch, replacements))
    merged = np.array(batch, copy=True)
    for i in np.flatnonzero(rows):
        merged[i] = replacements[i]
    return merged


class VectorLiteeBonus(VectorWrapper):
    """Adds the Litee bonus to every sub-env's reward, one engine call per step.

    Args:
        env: the vector env to wrap.
        embed_fn: maps the batch of observations to embeddings, shape (n, d);
            called once per step on the whole batch.
        bonus: the `litee.Bonus` to use; None to make one on the first step.
        update: False for evaluation: bonuses are queried, nothing is learned.
        head: a Litee+ `litee.torch.InverseDynamicsHead`; the bonus is then
            computed on its projection of each embedding.
        **config: settings of the Bonus made when `bonus` is None.

    In "run" scope all sub-envs share one covariance; in "episode" scope
    sub-env i has env id i, reset when its episode ends. Autoreset is handled
    as gymnasium 1.x defines it: in NEXT_STEP mode the reset step of a
    sub-env is neither observed nor given a bonus; in SAME_STEP mode the
    terminal transition is embedded from `info["final_obs"]`.
    """

    def __init__(
        self,
        env: VectorEnv,
        embed_fn: EmbedFn,
        bonus: Bonus | None = None,
        *,
        update: bool = True,
        head: Any = None,
        **config: Any,
    ) -> None:
        super().__init__(env)
        self.embed_fn = embed_fn
        self.update = update
        self.head = head
        self._holder = _BonusHolder(bonus, config)
        self._autoreset = AutoresetMode(env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP))
        self._resetting = np.zeros(self.num_envs, dtype=bool)
        self._env_ids = np.arange(self.num_envs, dtype=np.uint64)

    @property
    def bonus(self) -> Bonus | None:
        """The Bonus in use (None until the first step when made lazily)."""
        return self._holder.bonus

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        mask = None if options is None else options.get("reset_mask")
        starting = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if self._holder.bonus is not None and self.update:
            self._holder.bonus.end_episodes(np.flatnonzero(starting))
        self._resetting &= ~starting
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        done = np.logical_or(terminations, truncations)
        next_obs = obs
        if self._autoreset == AutoresetMode.SAME_STEP:
            observed = np.ones(self.num_envs, dtype=bool)
            if done.any():
                next_obs = _replace_rows(obs, done, infos["final_obs"])
        else:
            observed = ~self._resetting

        embeddings = _embed(self.embed_fn, next_obs, self.head)
        bonus = self._holder.get(embeddings)
        if self.update:  # the sub-envs that had a transition, and the episodes they finished
            deltas = _observe_step(bonus, embeddings, done & observed, self._env_ids, observed)
        elif observed.all():  # the usual step: every sub-env, no gathering or scattering
            deltas = bonus.query(embeddings, self._env_ids).reward
        else:
            deltas = np.zeros(self.num_envs, dtype=np.float64)
            if observed.any():
                deltas[observed] = bonus.query(embeddings[observed], self._env_ids[observed]).reward
        self._resetting = done

        infos = dict(infos)
        infos["extrinsic_reward"] = rewards
        infos["litee_bonus"] = deltas
        infos["_litee_bonus"] = observed
        return obs, rewards + deltas, terminations, truncations, infos
