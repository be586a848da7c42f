#!/usr/bin/env bash
# The main job: sets up the checkout, then trains PPO with the Litee bonus
# (the dense preset: UCB, alpha 0.02; embedded engine) on MuJoCo Swimmer-v5
# for 200k steps, a few minutes on two cores. Extra arguments go to
# examples/ppo_continuous.py.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
cd "$root"
exec .venv/bin/python examples/ppo_continuous.py "$@"
