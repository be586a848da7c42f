"""The examples run end to end, as a user would start them."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("mode", ["ucb", "off"])
def test_ppo_continuous_trains_and_writes_its_curve(tmp_path, mode):
    args = ["--total-timesteps", "2048", "--num-steps", "1024", "--num-minibatches", "8", "--update-epochs", "2"]
    run = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "ppo_continuous.py"),
            *args,
            "--litee",
            mode,
            "--output",
            str(tmp_path),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    assert "Swimmer-v5, PPO, litee=" + mode in run.stdout
    assert ("litee:" in run.stdout) == (mode != "off")
    with open(tmp_path / "curve.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["global_step"]) for r in rows] == [1024, 2048]
    bonuses = [float(r["litee_bonus"]) for r in rows]
    assert all(b > 0 for b in bonuses) if mode == "ucb" else all(b == 0 for b in bonuses)
