#!/usr/bin/env bash
# Every check: sets up the checkout, then formatting, lints, the Rust tests
# and the Python tests (engine against the numpy oracle, wrappers on real
# gymnasium and MuJoCo envs, the PPO example end to end).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup.sh"
cd "$root"
export PATH="$root/.venv/bin:$PATH"

echo "== cargo fmt";            cargo fmt --check
echo "== cargo clippy";         cargo clippy --all-targets -- -D warnings
echo "== cargo clippy (python)"; cargo clippy --features python -- -D warnings
echo "== ruff";                 ruff check python_client tests examples bench fuzz && ruff format --check python_client tests examples bench fuzz
echo "== cargo test";           cargo test
echo "== pytest";               python -m pytest tests/python -q
