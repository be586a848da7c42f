"""Litee around a Stable-Baselines3 agent: PPO or SAC, unchanged but for one line.

The agent is built as usual, and `critic_embedding(model)` reads the critic's
penultimate layer: PPO's value net (64 units), SAC's first Q-network on
(s', mu(s')) (256 units). PPO gets the bonus from the `LiteeRolloutBonus`
callback, once per rollout; SAC stores each transition as it happens, so its
VecEnv is wrapped in `LiteeVecEnv`. SB3's Monitor sits inside, so the episode
returns it logs are the env's own.

    python examples/sb3_litee.py --algo ppo --env-id Swimmer-v5 --total-timesteps 100000
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env

import litee
from litee.sb3 import LiteeRolloutBonus, LiteeVecEnv, critic_embedding


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    p.add_argument("--env-id", default="Swimmer-v5")
    p.add_argument("--total-timesteps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--output", type=Path, default=None, help="run folder (default: runs/<env>__sb3-<algo>__<seed>)")
    litee.presets.add_arguments(p, "dense")
    args = p.parse_args(argv)
    config = litee.presets.from_arguments(args)  # None for --litee off
    torch.set_num_threads(1)

    venv = make_vec_env(args.env_id, n_envs=1 if args.algo == "sac" else 4, seed=args.seed)
    algo = PPO if args.algo == "ppo" else SAC
    model = algo("MlpPolicy", venv, seed=args.seed, device="cpu")
    callback = None
    if config is not None:
        run = None if args.litee_backend == "embedded" else f"sb3-{args.algo}-{os.getpid()}"
        settings = dict(**config, seed=args.seed, backend=args.litee_backend, run=run)
        if args.algo == "ppo":
            callback = LiteeRolloutBonus(critic_embedding(model), **settings)
        else:
            model.set_env(LiteeVecEnv(model.get_env(), critic_embedding(model), **settings))
    start_time = time.time()
    model.learn(total_timesteps=args.total_timesteps, callback=callback)
    elapsed = time.time() - start_time

    returns = [info["r"] for info in model.ep_info_buffer]
    final = f"{np.mean(returns):.2f}" if returns else "n/a (no episode finished)"
    variant = config["mode"] if config else "off"
    print(f"\n{args.env_id}, SB3 {args.algo.upper()}, litee={variant}, seed {args.seed}")
    steps = model.num_timesteps
    print(f"  steps:           {steps} in {elapsed:.0f}s ({steps / elapsed:.0f} steps/s)")
    print(f"  episodic return: {final} (mean of the last {len(returns)} episodes, extrinsic)")
    bonus = None if config is None else (callback or model.get_env()).bonus
    if bonus is not None:
        stats = bonus.stats()
        print(f"  litee:           {stats['rows']} embeddings, last mean bonus {stats['last_mean_bonus']:.4f}")
    run_dir = args.output or Path("runs") / f"{args.env_id}__sb3-{args.algo}__{args.seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    summary = {  # what the study runner, the benches and the tests read
        "example": "sb3_litee",
        "env_id": args.env_id,
        "algo": args.algo,
        "litee": variant,
        "seed": args.seed,
        "steps": steps,
        "seconds": elapsed,
        "steps_per_second": steps / elapsed,
        "episodic_return": float(np.mean(returns)) if returns else None,
        "return_episodes": len(returns),
        "bonus": None if bonus is None else {**bonus.stats(), "config": bonus.config},
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"  summary:         {run_dir / 'summary.json'}")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
