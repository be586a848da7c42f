"""What durability costs: observe through litee-server over ipc with no data
folder, and with `--data-dir` in each `--fsync` mode, side by side in one run.

B = 1: the p50 and p99 latency of one observe. B = 64: embeddings per second.
Each figure comes with its ratio to the server without a data folder,
measured in the same run. The modes are measured in turn, `--rounds` times
over, and each keeps its best round, so that a load that drifts during the
run (a shared machine) does not favour the mode measured last. The data folder is a temporary folder (the
machine's disk; `--tmp DIR` picks another, for example a tmpfs or the disk
a real deployment would use).

    python bench/bench_durability.py --dim 256
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from bench_sidecar import BINARY, latency, throughput

import litee

from stats import machine

MODES = ["none", "no", "everysec", "always"]


def start(ipc: str, data: Path | None, fsync: str) -> subprocess.Popen:
    args = [str(BINARY), "--bind", ipc, "--log-format", "json"]
    if data is not None:
        args += ["--data-dir", str(data), "--fsync", fsync]
    process = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
    for line in process.stderr:
        if json.loads(line)["fields"]["message"] == "ready":
            break
    return process


def measure(mode: str, dim: int, seconds: float, calls: int, workdir: Path) -> dict:
    data = None if mode == "none" else workdir / f"data-{mode}"
    ipc = f"ipc://{workdir}/{mode}.sock"
    process = start(ipc, data, mode)
    try:
        rng = np.random.default_rng(0)
        one = litee.Bonus(dim, backend=ipc, run="b1")
        row = rng.normal(size=(1, dim)).astype(np.float32)
        p50, p99 = latency(lambda: one.observe(row), calls)
        many = litee.Bonus(dim, backend=ipc, run="b64")
        pool = rng.normal(size=(200_000, dim)).astype(np.float32)
        rate = throughput(many, pool, 64, seconds)
        journal = sum(f.stat().st_size for f in data.glob("*.journal")) if data else 0
    finally:
        process.terminate()
        process.wait(30)
    return {"p50": p50, "p99": p99, "rate": rate, "journal": journal}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=2.0, help="for the B = 64 throughput, per round")
    parser.add_argument("--calls", type=int, default=1000, help="B = 1 observes timed, per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--tmp", type=Path, default=None, help="where the data folders go")
    args = parser.parse_args()
    print(f"litee {litee.__version__}, d = {args.dim}, ipc; {machine()}")
    rounds: dict[str, list[dict]] = {mode: [] for mode in MODES}
    for _ in range(args.rounds):
        for mode in MODES:
            with tempfile.TemporaryDirectory(dir=args.tmp) as workdir:
                rounds[mode].append(measure(mode, args.dim, args.seconds, args.calls, Path(workdir)))
    results = {
        mode: {
            "p50": min(r["p50"] for r in runs),
            "p99": min(r["p99"] for r in runs),
            "rate": max(r["rate"] for r in runs),
            "journal": max(r["journal"] for r in runs),
        }
        for mode, runs in rounds.items()
    }
    print(f"best of {args.rounds} rounds each; data folders in {args.tmp or tempfile.gettempdir()}")
    base = results["none"]
    print("\n| data folder | B = 1 p50 µs | p99 µs | p50 vs none | B = 64 embeddings/s | vs none | journal bytes |")
    print("|---|---|---|---|---|---|---|")
    for mode, r in results.items():
        name = "none" if mode == "none" else f"--fsync {mode}"
        print(
            f"| {name} | {r['p50']:,.0f} | {r['p99']:,.0f} | {r['p50'] / base['p50']:.2f}x "
            f"| {r['rate']:,.0f} | {r['rate'] / base['rate']:.2f}x | {r['journal']:,} |"
        )


if __name__ == "__main__":
    main()
