"""The chaos experiment, short: client processes observe into one run while
the real litee-server is killed with kill -9 at random moments and restarted
(bench/chaos.py runs the long version and prints its figures)."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import chaos  # noqa: E402


@pytest.mark.parametrize("fsync", ["always", "everysec"])
def test_kill_9_at_random_moments_loses_nothing_and_applies_nothing_twice(tmp_path, fsync):
    result = chaos.chaos(tmp_path, clients=3, batches=120, rows=8, dim=16, fsync=fsync, seed=1)
    assert result["kills"] >= 3, result
    assert result["restarts_that_replayed_a_journal"] >= 1, result
    assert result["final_rows"] == 3 * 120 * 8, result
    assert result["each_batch_once"], result
    assert result["bonuses_bit_identical"], result
    assert result["state_bit_identical"], result
