"""The contract's accuracy bound at scale: litee's b against an exact solve.

Observes 10^6 unit-norm random embeddings (batches of 64) at each d and, at
checkpoints, compares `query(probes).variance` with phi^T A^-1 phi from a
Cholesky solve of the explicitly summed A in float64. The contract asks for
a relative error <= 1e-6 and b > 0 throughout (float64, the default).

--precision float32 measures the opt-in float32 matrices the same way.
--decay K scales embedding coordinate i by 10^(-K i / d) before the rows are
normalised, so A's spectrum spans K decades instead of being nearly flat.

    python bench/bench_accuracy.py                 # d in {64, 256, 512}, N = 10^6
    python bench/bench_accuracy.py --dims 256 --precision float32 --decay 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import litee


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", type=int, nargs="+", default=[64, 256, 512])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--precision", choices=["float64", "float32"], default="float64")
    parser.add_argument("--decay", type=float, default=0.0, help="decades the embeddings' spectrum spans")
    args = parser.parse_args()
    print(f"precision {args.precision}, spectrum over {args.decay:g} decades")
    checkpoints = sorted({n for n in (1_000, 10_000, 100_000, args.rows) if n <= args.rows})
    print(f"{'d':>4} {'rows':>9} {'max rel err':>12} {'min b':>10} {'seconds':>8}")
    for d in args.dims:
        rng = np.random.default_rng(d)
        bonus = litee.Bonus(d, precision=args.precision)
        a = np.eye(d)
        scale = 10.0 ** (-args.decay * np.arange(d) / d)
        probes = rng.standard_normal((32, d)) * scale
        probes /= np.linalg.norm(probes, axis=1, keepdims=True)
        seen, min_b, start = 0, np.inf, time.perf_counter()
        for checkpoint in checkpoints:
            while seen < checkpoint:
                rows = rng.standard_normal((min(8192, checkpoint - seen), d)) * scale
                rows /= np.linalg.norm(rows, axis=1, keepdims=True)
                for batch in np.split(rows, range(64, len(rows), 64)):
                    min_b = min(min_b, bonus.observe(batch).variance.min())
                a += rows.T @ rows
                seen += len(rows)
            c = np.linalg.cholesky(a)
            y = np.linalg.solve(c, probes.T)
            exact = (y * y).sum(0)
            error = np.max(np.abs(bonus.query(probes).variance - exact) / exact)
            print(f"{d:>4} {seen:>9} {error:>12.1e} {min_b:>10.2e} {time.perf_counter() - start:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
