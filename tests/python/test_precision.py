"""precision="float32": the engine's float32 matrices against the float64 oracle, through every backend."""

import numpy as np
import pytest

import litee

from oracle import Oracle, draws_of
from sidecar import Server

D = 24

# float32 keeps b to about float32's precision: the bound the README states.
FLOAT32_RTOL = 1e-5


def unit_rows(rng, count, d=D):
    rows = rng.standard_normal((count, d))
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


@pytest.mark.parametrize("scope", ["run", "episode"])
@pytest.mark.parametrize("mode", ["ucb", "ts"])
def test_float32_matches_the_oracle_to_float32_precision(scope, mode):
    rng = np.random.default_rng(3)
    config = dict(ridge=0.5, alpha=0.4, mode=mode, scope=scope, normalize="std")
    bonus = litee.Bonus(D, precision="float32", seed=2, **config)
    exact = litee.Bonus(D, seed=2, **config)
    oracle = Oracle(D, **config)
    worst = 0.0
    # Enough rows to re-anchor many times (the pending block holds 16 at d = 24).
    for step, batch in enumerate([1, 7, 64, 3, 200, 33] * 4):
        rows = unit_rows(rng, batch) * rng.uniform(0.3, 2.0)
        ids = rng.integers(0, 3, size=batch) if scope == "episode" else None
        out = bonus.observe(rows, ids)
        draws = draws_of(out, "sqrt") if mode == "ts" else None
        b, _, _ = oracle.observe(rows, ids, draws)
        np.testing.assert_allclose(out.variance, b, rtol=FLOAT32_RTOL)
        worst = max(worst, float(np.max(np.abs(out.variance - b) / b)))
        reference = exact.observe(rows, ids)
        if mode == "ts":
            # The same seeded stream: the draws are the float64 run's (as
            # recovered from bonus / width, to rounding).
            np.testing.assert_allclose(draws, draws_of(reference, "sqrt"), rtol=1e-12)
        if scope == "episode" and step % 3 == 2:
            for run in (bonus, exact, oracle):
                run.end_episodes([step % 3])
    # float32 is really in use: its error is far above float64's 1e-15.
    assert worst > 1e-9, worst
    assert bonus.config["precision"] == "float32"


def test_float32_state_saves_restores_and_continues_bit_for_bit():
    rng = np.random.default_rng(4)
    bonus = litee.Bonus(D, precision="float32", mode="ts", seed=9)
    bonus.observe(unit_rows(rng, 150))
    restored = litee.Bonus.from_state(bonus.state_dict())
    assert restored.config["precision"] == "float32"
    for _ in range(5):
        rows = unit_rows(rng, 40)
        for got, want in zip(restored.observe(rows), bonus.observe(rows)):
            np.testing.assert_array_equal(got, want)
    assert restored.state_dict()["state"] == bonus.state_dict()["state"]


def test_float32_refuses_a_ridge_outside_its_range_by_name():
    with pytest.raises(litee.LiteeError, match=r"ridge must be in 1e-30..=1e20 with precision float32") as refused:
        litee.Bonus(D, precision="float32", ridge=1e-35)
    assert refused.value.code == "invalid_config"
    litee.Bonus(D, ridge=1e-35)  # float64 takes it


def test_float32_through_a_server_is_bit_identical_to_embedded():
    with Server("--bind", "tcp://127.0.0.1:*") as server:
        remote = litee.Bonus(D, backend=server.address, run="f32", precision="float32", mode="ts", seed=1)
        local = litee.Bonus(D, precision="float32", mode="ts", seed=1)
        rng = np.random.default_rng(6)
        for batch in [1, 5, 64, 2, 100]:
            rows = unit_rows(rng, batch).astype(np.float32 if batch % 2 else np.float64)
            for got, want in zip(remote.observe(rows), local.observe(rows)):
                np.testing.assert_array_equal(got, want)
        assert remote.config == local.config
        assert remote.state_dict()["state"] == local.state_dict()["state"]
        # The run's config names its precision, so attaching with another is refused.
        with pytest.raises(litee.LiteeError, match="precision=float32"):
            litee.Bonus(D, backend=server.address, run="f32", mode="ts", seed=1)
