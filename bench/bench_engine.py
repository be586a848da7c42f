"""Engine throughput and accuracy: litee against the usual ways to keep A^-1.

Every contender observes the same unit-norm random embeddings in batches of
B, computing each row's in-order variance b = phi^T A^-1 phi and updating A.
All run single-threaded in this one process (BLAS pinned to one thread):

- litee: the Rust engine through its Python API (`Bonus.observe`);
- litee float32: the same with precision="float32" (opt-in);
- listing-1: the paper's Listing 1, torch.inverse of A every step (float32);
- e3b-torch-sm: E3B's torch Sherman-Morrison update of A^-1 (float32);
- numpy-sm: Sherman-Morrison in numpy (float64);
- numpy-woodbury: one Woodbury update per batch in numpy (float64).

Accuracy is the largest relative error of b on probe embeddings against a
Cholesky solve of the explicitly summed A (float64), after every row a
contender processed. Each contender runs for about --seconds.

Before each d's contenders it also measures what this machine can do at all,
one thread, numpy's BLAS. "batched bound" is a matrix product's rate (64 x d by
d x d) over d^2. An engine that meets the contract's accuracy by re-anchoring to
the exactly summed A spends at least d^2 multiply-adds per row (d^2/2 for b
against a d x d triangular state, d^2/2 to add the row to A), so it cannot
observe more rows/s than that. "one pass at B = 1" is the calls/s of one d x d
matrix-vector product from Python: what streaming d^2 numbers per call costs
here, the yardstick for B = 1, where a row is bound by streaming its state.
These machines share cores: the rates can halve from one minute to the next,
so compare figures within one run.

    python bench/bench_engine.py            # d in {64, 256, 512}, B in {1, 16, 64}
    python bench/bench_engine.py --dims 256 --kernels avx2   # also litee on its AVX2 path
"""

from __future__ import annotations

import argparse
import os
import time

for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import numpy as np  # noqa: E402
import torch  # noqa: E402

import litee  # noqa: E402
from litee import _engine  # noqa: E402

from stats import machine  # noqa: E402

torch.set_num_threads(1)
RIDGE = 1.0


class Litee:
    name = "litee"
    precision = "float64"

    def __init__(self, d):
        self.bonus = litee.Bonus(d, ridge=RIDGE, precision=self.precision)

    def observe(self, rows):
        self.bonus.observe(rows)

    def variances(self, probes):
        return self.bonus.query(probes).variance


class LiteeFloat32(Litee):
    name = "litee float32"
    precision = "float32"


class Listing1:
    """The paper's Listing 1: invert the covariance at every step."""

    name = "listing-1"

    def __init__(self, d):
        self.cov = torch.eye(d) * RIDGE

    def observe(self, rows):
        for emb in torch.as_tensor(rows, dtype=torch.float32):
            cov_inverse = torch.inverse(self.cov)
            bonus = torch.dot(emb, torch.mv(cov_inverse, emb))
            float(np.sqrt(bonus.item()))
            self.cov += torch.outer(emb, emb)

    def variances(self, probes):
        p = torch.as_tensor(probes, dtype=torch.float32)
        return ((p @ torch.inverse(self.cov)) * p).sum(1).double().numpy()


class E3BTorch:
    """E3B's elliptical bonus update: Sherman-Morrison on A^-1, in torch."""

    name = "e3b-torch-sm"

    def __init__(self, d):
        self.cov_inverse = torch.eye(d) * (1.0 / RIDGE)
        self.outer = torch.empty(d, d)

    def observe(self, rows):
        for h in torch.as_tensor(rows, dtype=torch.float32):
            u = torch.mv(self.cov_inverse, h)
            b = torch.dot(h, u).item()
            torch.outer(u, u, out=self.outer)
            self.cov_inverse.sub_(self.outer.mul_(1.0 / (1.0 + b)))

    def variances(self, probes):
        p = torch.as_tensor(probes, dtype=torch.float32)
        return ((p @ self.cov_inverse) * p).sum(1).double().numpy()


class NumpySM:
    """Sherman-Morrison in numpy, float64, updating A^-1 in place."""

    name = "numpy-sm"

    def __init__(self, d):
        self.inv = np.eye(d) / RIDGE

    def observe(self, rows):
        for phi in rows:
            u = self.inv @ phi
            b = phi @ u
            self.inv -= np.outer(u, u / (1.0 + b))

    def variances(self, probes):
        return ((probes @ self.inv) * probes).sum(1)


class NumpyWoodbury:
    """One Woodbury update per batch; in-order b from the Cholesky pivots of I + M."""

    name = "numpy-woodbury"

    def __init__(self, d):
        self.inv = np.eye(d) / RIDGE

    def observe(self, rows):
        u = rows @ self.inv
        m = u @ rows.T
        factor = np.linalg.cholesky(np.eye(len(rows)) + m)
        np.diag(factor) ** 2 - 1.0  # the in-order variances
        z = np.linalg.solve(factor, u)
        self.inv -= z.T @ z

    def variances(self, probes):
        return ((probes @ self.inv) * probes).sum(1)


CONTENDERS = [Litee, LiteeFloat32, Listing1, E3BTorch, NumpySM, NumpyWoodbury]


def exact_variances(rows, probes):
    a = RIDGE * np.eye(rows.shape[1]) + rows.T @ rows
    c = np.linalg.cholesky(a)
    y = np.linalg.solve(c, probes.T)
    return (y * y).sum(0)


def blas_rates(d, seconds=0.5, windows=5):
    """Best multiply-adds/s of a 64 x d by d x d product and of one d x d matrix-vector product per call."""
    rng = np.random.default_rng(1)
    square, block, vector = rng.standard_normal((d, d)), rng.standard_normal((64, d)), rng.standard_normal(d)
    rates = []
    for left, fmas in ((block, 64 * d * d), (vector, d * d)):
        out, best = np.empty(left.shape), 0.0
        for _ in range(windows):
            start, calls = time.perf_counter(), 0
            while time.perf_counter() - start < seconds / windows:
                np.matmul(left, square, out=out)
                calls += 1
            best = max(best, calls * fmas / (time.perf_counter() - start))
        rates.append(best)
    return rates


def measure(contender_cls, pool, batch, probes, seconds, windows=5):
    """Best embeddings/s over `windows` timed windows (these machines are noisy),
    and the accuracy after every row the contender processed."""
    contender = contender_cls(pool.shape[1])
    contender.observe(pool[:batch])  # warm up
    done, best = batch, 0.0
    for _ in range(windows):
        start, rows = time.perf_counter(), 0
        while done + batch <= len(pool) and time.perf_counter() - start < seconds / windows:
            contender.observe(pool[done : done + batch])
            done, rows = done + batch, rows + batch
        if rows:
            best = max(best, rows / (time.perf_counter() - start))
    exact = exact_variances(pool[:done], probes)
    error = float(np.max(np.abs(contender.variances(probes) - exact) / exact))
    return best, error, done


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", type=int, nargs="+", default=[64, 256, 512])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--seconds", type=float, default=1.5, help="time per contender and setting")
    parser.add_argument("--rows", type=int, default=1_000_000, help="embedding pool size (capped at 1 GB)")
    parser.add_argument(
        "--kernels",
        nargs="+",
        default=[],
        help="also run litee with these instruction sets forced (avx512, avx2, portable; results are the same bits)",
    )
    args = parser.parse_args()
    default_kernels = _engine.kernels()

    rng = np.random.default_rng(0)
    print(machine())
    print(f"litee {litee.__version__} (kernels: {default_kernels}), numpy {np.__version__}, torch {torch.__version__}")
    print("one thread each")
    header = f"{'d':>4} {'B':>3}  {'contender':<15} {'embeddings/s':>13} {'rows':>8} {'max rel err':>12}"
    summary, bounds = [], []
    for d in args.dims:
        pool = rng.standard_normal((min(args.rows, 125_000_000 // d), d))
        pool /= np.linalg.norm(pool, axis=1, keepdims=True)
        probes = pool[-16:]
        gemm, gemv = blas_rates(d)
        print(
            f"\nd = {d}, this machine, one thread: matrix product {gemm / 1e9:.1f} G multiply-adds/s, "
            f"batched bound {gemm / d**2:,.0f} rows/s; one pass at B = 1 {gemv / d**2:,.0f} calls/s"
        )
        bounds.append((d, gemm, gemv))
        for batch in args.batches:
            print("\n" + header)
            rates = {}
            runs = [(cls, cls.name, None) for cls in CONTENDERS]
            runs[1:1] = [(Litee, f"litee {kernels}", kernels) for kernels in args.kernels]
            for cls, name, kernels in runs:
                _engine.set_kernels(kernels)  # None: the default, the widest this CPU has
                rate, error, done = measure(cls, pool[:-16], batch, probes, args.seconds)
                rates[name] = rate
                print(f"{d:>4} {batch:>3}  {name:<15} {rate:>13,.0f} {done:>8} {error:>12.1e}", flush=True)
            best_name = max((n for n in rates if not n.startswith("litee")), key=rates.get)
            ratio = rates["litee"] / rates[best_name]
            single = rates["litee float32"]
            summary.append((d, batch, rates["litee"], best_name, rates[best_name], ratio, single))
            print(f"{'':>10}litee / best baseline ({best_name}): {ratio:.2f}x")
            print(f"{'':>10}litee float32 / litee: {single / rates['litee']:.2f}x")
            for kernels in args.kernels:
                forced = rates[f"litee {kernels}"] / rates["litee"]
                print(f"{'':>10}litee with {kernels} kernels / litee with {default_kernels}: {forced:.2f}x")

    print(
        "\n| d | B | litee embeddings/s | best baseline | its embeddings/s | litee / best "
        "| float32 | float32 / float64 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for d, batch, rate, best_name, best, ratio, single in summary:
        print(
            f"| {d} | {batch} | {rate:,.0f} | {best_name} | {best:,.0f} | {ratio:.2f}x "
            f"| {single:,.0f} | {single / rate:.2f}x |"
        )
    print("\n| d | matrix product (G multiply-adds/s) | batched bound (rows/s) | one pass at B = 1 (calls/s) |")
    print("|---|---|---|---|")
    for d, gemm, gemv in bounds:
        print(f"| {d} | {gemm / 1e9:.1f} | {gemm / d**2:,.0f} | {gemv / d**2:,.0f} |")


if __name__ == "__main__":
    main()
