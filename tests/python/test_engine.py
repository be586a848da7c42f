"""The embedded engine against the numpy oracle of the bonus contract."""

import pickle
import threading

import numpy as np
import pytest

import litee

from oracle import Oracle, draws_of


def unit_rows(rng, n, d):
    rows = rng.standard_normal((n, d))
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def assert_close(got, want, rtol=1e-9):
    np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-12)


@pytest.mark.parametrize("scope", ["run", "episode"])
@pytest.mark.parametrize("form", ["sqrt", "quadratic"])
@pytest.mark.parametrize("normalize", ["none", "std"])
@pytest.mark.parametrize("mode", ["ucb", "ts"])
@pytest.mark.parametrize("first_row", ["bonus", "zero"])
def test_observe_matches_the_oracle(scope, form, normalize, mode, first_row):
    rng = np.random.default_rng(0)
    d, envs = 6, 3
    config = dict(ridge=0.3, alpha=0.7, mode=mode, scope=scope, form=form, normalize=normalize, first_row=first_row)
    bonus = litee.Bonus(d, seed=5, **config)
    oracle = Oracle(d, **config)
    for step, batch in enumerate([1, 5, 64, 3, 130, 2, 70]):
        rows = rng.standard_normal((batch, d)) * rng.uniform(0.1, 3.0)
        ids = rng.integers(0, envs, size=batch) if scope == "episode" else None
        out = bonus.observe(rows, ids)
        draws = draws_of(out, form) if mode == "ts" else None
        b, beta, reward = oracle.observe(rows, ids, draws)
        assert_close(out.variance, b)
        assert_close(out.bonus, beta)
        assert_close(out.reward, reward)
        if scope == "episode" and step % 2:
            ended = [step % envs]
            bonus.end_episodes(ended)
            oracle.end_episodes(ended)
    assert bonus.stats()["rows"] == 275


@pytest.mark.parametrize("scope", ["run", "episode"])
def test_query_matches_the_oracle_and_changes_nothing(scope):
    rng = np.random.default_rng(1)
    d = 5
    bonus = litee.Bonus(d, scope=scope, normalize="std", alpha=0.2)
    twin = litee.Bonus(d, scope=scope, normalize="std", alpha=0.2)
    oracle = Oracle(d, scope=scope, normalize="std", alpha=0.2)
    ids = np.array([0, 1, 0, 2]) if scope == "episode" else None
    for _ in range(3):
        rows = rng.standard_normal((4, d))
        bonus.observe(rows, ids)
        twin.observe(rows, ids)
        oracle.observe(rows, ids)
        probe = rng.standard_normal((4, d))
        before = bonus.state_dict()
        got = bonus.query(probe, ids)
        assert bonus.state_dict() == before
        b, beta, reward = oracle.query(probe, ids)
        assert_close(got.variance, b)
        assert_close(got.reward, reward)
    rows = rng.standard_normal((4, d))
    assert np.array_equal(bonus.observe(rows, ids).reward, twin.observe(rows, ids).reward)


def test_query_draws_do_not_disturb_the_observe_stream():
    rng = np.random.default_rng(2)
    rows = rng.standard_normal((50, 4))
    queried, plain = litee.Bonus(4, mode="ts", seed=3), litee.Bonus(4, mode="ts", seed=3)
    queried.query(rows)
    assert np.array_equal(queried.observe(rows).bonus, plain.observe(rows).bonus)


def test_episode_scope_restarts_from_ridge_after_an_episode_end():
    bonus = litee.Bonus(3, scope="episode", ridge=2.0)
    phi = np.array([[1.0, 0.0, 0.0]])
    first = bonus.observe(phi, [7]).variance[0]
    assert bonus.observe(phi, [7]).variance[0] < first
    assert bonus.observe(phi, [8]).variance[0] == first  # another env is independent
    bonus.end_episodes([7])
    assert bonus.observe(phi, [7]).variance[0] == first
    assert first == pytest.approx(0.5, rel=1e-15)


def test_thompson_draws_are_standard_normal_and_reproducible():
    rng = np.random.default_rng(3)
    rows = unit_rows(rng, 20000, 8)
    a = litee.Bonus(8, mode="ts", seed=11).observe(rows)
    z = draws_of(a)
    assert abs(z.mean()) < 4 / np.sqrt(len(z))
    assert abs(z.var() - 1.0) < 0.05
    # The bonus is N(0, b): scaled by sqrt(b) it has unit variance too.
    assert abs((a.bonus / np.sqrt(a.variance)).std() - 1.0) < 0.05
    again = litee.Bonus(8, mode="ts", seed=11).observe(rows)
    assert np.array_equal(a.bonus, again.bonus)
    other = litee.Bonus(8, mode="ts", seed=12).observe(rows)
    assert not np.array_equal(a.bonus, other.bonus)
    assert np.array_equal(a.variance, other.variance)


def test_batching_never_changes_a_result():
    rng = np.random.default_rng(4)
    rows = rng.standard_normal((500, 16))
    whole = litee.Bonus(16, mode="ts", normalize="none").observe(rows)
    one_by_one = litee.Bonus(16, mode="ts", normalize="none")
    singles = [one_by_one.observe(r) for r in rows]
    assert np.array_equal(whole.variance, np.concatenate([s.variance for s in singles]))
    assert np.array_equal(whole.bonus, np.concatenate([s.bonus for s in singles]))


def test_float32_and_float64_inputs_agree():
    rows = np.random.default_rng(5).standard_normal((10, 4)).astype(np.float32)
    a = litee.Bonus(4).observe(rows)
    b = litee.Bonus(4).observe(rows.astype(np.float64))
    assert np.array_equal(a.variance, b.variance)
    # Non-contiguous views and Python lists are accepted too.
    wide = np.repeat(rows.astype(np.float64), 2, axis=1)[:, ::2]
    assert np.array_equal(litee.Bonus(4).observe(wide).variance, b.variance)
    assert np.array_equal(litee.Bonus(4).observe(rows.tolist()).variance, b.variance)


def test_a_single_row_may_be_one_dimensional():
    out = litee.Bonus(3).observe(np.array([3.0, 0.0, 4.0]))
    assert out.variance.shape == (1,) and out.variance[0] == pytest.approx(25.0)


BAD_BATCHES = [
    ("wrong row length", np.ones((2, 5)), None, "expected rows of 4 values, got 5"),
    ("NaN", np.array([[1.0, np.nan, 0, 0]]), None, "non-finite value NaN at row 0, column 1"),
    ("inf", np.array([[0.0, 0, 0, 1], [0, 0, -np.inf, 0]]), None, "non-finite value -inf at row 1, column 2"),
    ("empty", np.zeros((0, 4)), None, "empty batch"),
    ("three dims", np.zeros((1, 1, 4)), None, "got 3 dimensions"),
    ("too many env ids", np.ones((2, 4)), [0, 1, 2], "3 env ids for 2 rows"),
    ("negative env id", np.ones((1, 4)), [-1], "must be >= 0"),
    ("norm overflows", np.full((2, 4), 1e200), None, "row 0 has squared norm inf"),
    ("norm over the limit", np.full((1, 4), 1e51), None, "row 0 has squared norm 4e102, over 1e100 x ridge"),
]


@pytest.mark.parametrize("value", [1e200, 1.4e154, -1e300])
def test_huge_finite_rows_are_refused_and_the_run_goes_on(value):
    # Such a row once left inf in the matrix, and the next ordinary rows hung
    # the engine for good.
    bonus = litee.Bonus(dim=4)
    with pytest.raises(litee.LiteeError, match="would overflow"):
        bonus.observe(np.full((2, 4), value))
    rows = np.random.default_rng(0).normal(size=(600, 4))
    out = bonus.observe(rows)
    assert np.isfinite(out.bonus).all() and (out.variance > 0).all()
    np.testing.assert_allclose(out.variance, Oracle(4).observe(rows)[0], rtol=1e-9)


@pytest.mark.parametrize("scope", ["run", "episode"])
@pytest.mark.parametrize("name,rows,ids,message", BAD_BATCHES, ids=[b[0] for b in BAD_BATCHES])
def test_bad_batches_are_rejected_and_change_nothing(scope, name, rows, ids, message):
    bonus = litee.Bonus(4, scope=scope, mode="ts", normalize="std")
    good_ids = [0, 1, 0]
    bonus.observe(np.eye(4)[:3], good_ids)
    before = bonus.state_dict()
    for call in (bonus.observe, bonus.query):
        with pytest.raises(litee.LiteeError, match=message.replace("(", r"\(")):
            call(rows, ids if ids is not None or scope == "run" else [0] * max(len(rows), 1))
    assert bonus.state_dict() == before


def test_episode_scope_requires_env_ids():
    bonus = litee.Bonus(2, scope="episode")
    with pytest.raises(litee.LiteeError, match="episode scope needs one env id per row"):
        bonus.observe(np.ones((1, 2)))


def test_first_row_zero_pays_nothing_for_a_fresh_matrix_and_still_draws():
    # E3B's rule: the first row of a matrix that holds no rows (each env's
    # episode in episode scope, the run's first row in run scope) earns 0;
    # its b is reported and it updates the matrix; Thompson draws go on as before.
    rng = np.random.default_rng(4)
    rows, ids = rng.normal(size=(12, 5)), np.array([0, 1, 0, 2, 1, 0, 2, 2, 1, 0, 1, 2])
    for scope in ["run", "episode"]:
        where = ids if scope == "episode" else None
        paid, unpaid = (litee.Bonus(5, mode="ts", scope=scope, seed=3, first_row=f) for f in ["bonus", "zero"])
        first, second = paid.observe(rows, where), unpaid.observe(rows, where)
        fresh = np.isin(np.arange(12), [0, 1, 3]) if scope == "episode" else np.arange(12) == 0
        assert np.all(second.bonus[fresh] == 0) and np.all(first.bonus[fresh] != 0)
        np.testing.assert_array_equal(second.bonus[~fresh], first.bonus[~fresh])
        np.testing.assert_array_equal(second.variance, first.variance)
        if scope == "episode":  # an ended episode's next row is fresh again; a new env's query is too
            paid.end_episodes([1])
            unpaid.end_episodes([1])
            again = unpaid.observe(rows[:2], [1, 1]).bonus
            assert again[0] == 0 and again[1] != 0 and paid.observe(rows[:2], [1, 1]).bonus[0] != 0
            assert np.all(unpaid.query(rows[:3], [7, 7, 0]).bonus[:2] == 0)
    assert litee.Bonus(3).config["first_row"] == "bonus"


@pytest.mark.parametrize(
    "config,message",
    [
        (dict(dim=0), "dim must be in 1..="),
        (dict(dim=3, ridge=0.0), "ridge must be finite and > 0"),
        (dict(dim=3, ridge=float("nan")), "ridge must be finite"),
        (dict(dim=3, alpha=-1.0), "alpha must be in 0..=1e100"),
        (dict(dim=3, alpha=1e101), "alpha must be in 0..=1e100"),
        (dict(dim=3, mode="greedy"), 'mode must be one of ucb, ts, got "greedy"'),
        (dict(dim=3, scope="global"), "scope must be one of run, episode"),
        (dict(dim=3, form="cubic"), "form must be one of sqrt, quadratic"),
        (dict(dim=3, normalize="minmax"), "normalize must be one of none, std"),
        (dict(dim=3, first_row="half"), 'first_row must be one of bonus, zero, got "half"'),
    ],
)
def test_bad_configs_are_rejected(config, message):
    with pytest.raises(litee.LiteeError, match=message):
        litee.Bonus(**config)


def test_state_round_trip_is_bit_identical():
    rng = np.random.default_rng(6)
    config = dict(mode="ts", normalize="std", scope="episode", seed=9)
    original = litee.Bonus(12, **config)
    ids = np.arange(4)
    for _ in range(40):  # past a fold of the pending block
        original.observe(rng.standard_normal((4, 12)), ids)
    saved = pickle.loads(pickle.dumps(original.state_dict()))
    restored = litee.Bonus(1)
    restored.load_state_dict(saved)
    assert restored.config == original.config
    for _ in range(30):
        rows = rng.standard_normal((4, 12))
        a, b = original.observe(rows, ids), restored.observe(rows, ids)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert original.state_dict() == restored.state_dict()


def test_a_bonus_pickles_with_its_state():
    bonus = litee.Bonus(3, mode="ts", seed=4)
    bonus.observe(np.eye(3))
    copy = pickle.loads(pickle.dumps(bonus))
    assert copy.config == bonus.config
    assert np.array_equal(copy.observe(np.ones(3)).bonus, bonus.observe(np.ones(3)).bonus)


def test_state_fits_in_a_torch_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    bonus = litee.Bonus(4, mode="ts")
    bonus.observe(np.eye(4))
    torch.save({"litee": bonus.state_dict()}, tmp_path / "ckpt.pt")
    restored = litee.Bonus(4)
    restored.load_state_dict(torch.load(tmp_path / "ckpt.pt")["litee"])
    assert np.array_equal(restored.observe(np.ones(4)).bonus, bonus.observe(np.ones(4)).bonus)


@pytest.mark.parametrize(
    "corrupt,message",
    [
        (lambda s: s[:20], "checksum mismatch"),
        (lambda s: b"XXXXX" + s[5:], "bad magic"),
        (lambda s: s[:6] + b"\x09\x00" + s[8:], "state format version 9"),
        (lambda s: s[:-1] + bytes([s[-1] ^ 1]), "checksum mismatch"),
    ],
)
def test_corrupt_state_is_rejected_and_changes_nothing(corrupt, message):
    bonus = litee.Bonus(3)
    bonus.observe(np.eye(3))
    state = bonus.state_dict()
    with pytest.raises(litee.LiteeError, match=message):
        bonus.load_state_dict({**state, "state": corrupt(state["state"])})
    with pytest.raises(litee.LiteeError, match="expected the dict returned by state_dict"):
        bonus.load_state_dict(b"junk")
    assert bonus.state_dict() == state


def test_one_bonus_is_safe_to_share_between_threads():
    bonus = litee.Bonus(32, mode="ts")
    rows = np.random.default_rng(7).standard_normal((16, 32))

    def work():
        for _ in range(200):
            bonus.observe(rows)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert bonus.stats()["rows"] == 4 * 200 * 16


def test_stats_report_the_last_batch():
    bonus = litee.Bonus(2, alpha=0.5)
    out = bonus.observe(np.array([[3.0, 4.0], [0.0, 1.0]]))
    stats = bonus.stats()
    assert stats["rows"] == 2 and stats["matrices"] == 1
    assert stats["last_max_bonus"] == pytest.approx(out.bonus.max())
    assert stats["last_mean_bonus"] == pytest.approx(out.bonus.mean())
    assert stats["last_mean_reward"] == pytest.approx(out.reward.mean())


@pytest.mark.parametrize("d,n", [(64, 1_000_000), (256, 100_000)])
def test_accuracy_against_an_exact_solve(d, n):
    """The contract's bound: relative error <= 1e-6 against a Cholesky solve."""
    rng = np.random.default_rng(8)
    bonus = litee.Bonus(d)
    a = np.eye(d)
    probes = unit_rows(rng, 8, d)
    checkpoints = {1_000, 10_000, n}
    seen, chunk = 0, 10_000
    while seen < n:
        take = min(chunk, n - seen, min(c for c in checkpoints if c > seen) - seen)
        rows = unit_rows(rng, take, d)
        out = bonus.observe(rows)
        assert (out.variance > 0).all()
        a += rows.T @ rows
        seen += take
        if seen in checkpoints:
            exact = np.array([Oracle(d).variance(a, p) for p in probes])
            got = bonus.query(probes).variance
            assert np.max(np.abs(got - exact) / exact) <= 1e-6, seen


def test_accuracy_holds_for_an_ill_conditioned_design():
    """Embeddings near a 4-dimensional subspace with a small ridge: A's condition
    number passes 1e6 (beyond that the explicitly summed oracle itself is no
    longer exact to 1e-6)."""
    rng = np.random.default_rng(9)
    d, n = 32, 200_000
    basis = np.linalg.qr(rng.standard_normal((d, 4)))[0]
    bonus = litee.Bonus(d, ridge=1e-3)
    a = 1e-3 * np.eye(d)
    for _ in range(n // 10_000):
        rows = rng.standard_normal((10_000, 4)) @ basis.T + 1e-3 * rng.standard_normal((10_000, d))
        bonus.observe(rows)
        a += rows.T @ rows
    assert np.linalg.cond(a) > 1e6
    probes = np.vstack([rng.standard_normal((4, 4)) @ basis.T, rng.standard_normal((4, d))])
    exact = np.array([Oracle(d).variance(a, p) for p in probes])
    got = bonus.query(probes).variance
    assert np.max(np.abs(got - exact) / exact) <= 1e-6
