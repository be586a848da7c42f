"""litee-server --threads: two runs side by side, and one run's latency while another is busy.

Both measured in this one run, each against `--threads 1` on the same machine:

- throughput: two client processes, each observing B-row batches (default
  64, d = 256) into its own run over ipc as fast as replies come; the
  embeddings/s of both together. Rounds alternate between the thread
  counts and each keeps its best (these machines are noisy);
- latency: p50 and p99 of a B = 1 observe on one run, over --calls calls,
  on an idle server and while another client process keeps a second run
  busy with large batches (default 1024 rows). The goal is a busy p99
  within 2x of the idle one.

    python bench/bench_threads.py
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import litee

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from stats import machine  # noqa: E402

BINARY = ROOT / "target" / "release" / "litee-server"


def start_server(address: str, threads: int) -> subprocess.Popen:
    process = subprocess.Popen(
        [str(BINARY), "--bind", address, "--threads", str(threads), "--log-format", "json"],
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in process.stderr:
        if json.loads(line)["fields"]["message"] == "ready":
            return process
    raise RuntimeError("litee-server did not start")


def stop(process: subprocess.Popen) -> None:
    process.terminate()
    process.wait(timeout=30)


def unit_rows(count: int, dim: int, seed: int) -> np.ndarray:
    rows = np.random.default_rng(seed).standard_normal((count, dim))
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def observer(address: str, run: str, dim: int, batch: int, seconds: float, start, results) -> None:
    """Observes `batch`-row batches into `run` for `seconds` after `start` is set; reports rows and time."""
    bonus = litee.Bonus(dim=dim, backend=address, run=run, timeout=60.0)
    pool = unit_rows(batch * 64, dim, seed=hash(run) % 1000)
    bonus.observe(pool[:batch])
    start.wait()
    began, rows, i = time.perf_counter(), 0, 0
    while time.perf_counter() - began < seconds:
        at = (i % 64) * batch
        bonus.observe(pool[at : at + batch])
        rows, i = rows + batch, i + 1
    results.put((rows, time.perf_counter() - began))
    bonus.close()


def side_by_side(address: str, threads: int, dim: int, batch: int, seconds: float) -> float:
    """Embeddings/s of two clients, each on its own run, at `threads`."""
    server = start_server(address, threads)
    try:
        start, results = multiprocessing.Event(), multiprocessing.Queue()
        clients = [
            multiprocessing.Process(target=observer, args=(address, f"run{i}", dim, batch, seconds, start, results))
            for i in range(2)
        ]
        for client in clients:
            client.start()
        time.sleep(1.0)  # both opened their runs
        start.set()
        done = [results.get(timeout=seconds + 120) for _ in clients]
        for client in clients:
            client.join()
        return sum(rows for rows, _ in done) / max(elapsed for _, elapsed in done)
    finally:
        stop(server)


def busy(address: str, dim: int, batch: int, ready, halt) -> None:
    """Keeps run "busy" observing `batch`-row batches until `halt` is set."""
    bonus = litee.Bonus(dim=dim, backend=address, run="busy", timeout=60.0)
    pool = unit_rows(batch * 4, dim, seed=7)
    bonus.observe(pool[:batch])
    ready.set()
    i = 0
    while not halt.is_set():
        bonus.observe(pool[(i % 4) * batch : (i % 4 + 1) * batch])
        i += 1
    bonus.close()


def probe_latency(address: str, threads: int, dim: int, calls: int, busy_batch: int | None) -> tuple[float, float]:
    """p50 and p99 (µs) of a B = 1 observe on run "probe", with run "busy" idle or busy."""
    server = start_server(address, threads)
    try:
        load = None
        if busy_batch:
            ready, halt = multiprocessing.Event(), multiprocessing.Event()
            load = multiprocessing.Process(target=busy, args=(address, dim, busy_batch, ready, halt))
            load.start()
            ready.wait(timeout=120)
        bonus = litee.Bonus(dim=dim, backend=address, run="probe", timeout=60.0)
        rows = unit_rows(256, dim, seed=3)
        for i in range(100):
            bonus.observe(rows[i % 256 : i % 256 + 1])
        samples = []
        for i in range(calls):
            began = time.perf_counter()
            bonus.observe(rows[i % 256 : i % 256 + 1])
            samples.append(time.perf_counter() - began)
        bonus.close()
        if load is not None:
            halt.set()
            load.join(timeout=120)
        micros = np.asarray(samples) * 1e6
        return float(np.percentile(micros, 50)), float(np.percentile(micros, 99))
    finally:
        stop(server)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--batch", type=int, default=64, help="rows per batch of the two side-by-side clients")
    parser.add_argument("--busy-batch", type=int, default=1024, help="rows per batch of the busy run")
    parser.add_argument("--seconds", type=float, default=5.0, help="length of one throughput round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=2, help="the thread count compared against 1")
    args = parser.parse_args()
    if not BINARY.exists():
        sys.exit(f"{BINARY} is missing: run scripts/setup.sh")
    print(f"# {machine()}")
    print(f"# d = {args.dim}, litee-server --threads {args.threads} against --threads 1, ipc\n")
    with tempfile.TemporaryDirectory() as tmp:
        address = f"ipc://{tmp}/bench.sock"
        best = {1: 0.0, args.threads: 0.0}
        for _ in range(args.rounds):
            for threads in best:
                best[threads] = max(best[threads], side_by_side(address, threads, args.dim, args.batch, args.seconds))
        one, many = best[1], best[args.threads]
        print(f"two runs, two clients, B = {args.batch}: embeddings/s (best of {args.rounds} rounds)\n")
        print("| --threads | embeddings/s | vs --threads 1 |")
        print("|---|---|---|")
        print(f"| 1 | {one:,.0f} | 1.00x |")
        print(f"| {args.threads} | {many:,.0f} | {many / one:.2f}x |")

        print(f"\nB = 1 observe on one run, another run busy with B = {args.busy_batch} batches ({args.calls} calls)\n")
        print("| --threads | idle p50 µs | idle p99 µs | busy p50 µs | busy p99 µs | busy p99 / idle p99 |")
        print("|---|---|---|---|---|---|")
        for threads in (1, args.threads):
            idle = probe_latency(address, threads, args.dim, args.calls, None)
            loaded = probe_latency(address, threads, args.dim, args.calls, args.busy_batch)
            print(
                f"| {threads} | {idle[0]:.0f} | {idle[1]:.0f} | {loaded[0]:.0f} | {loaded[1]:.0f} | "
                f"{loaded[1] / idle[1]:.2f}x |"
            )


if __name__ == "__main__":
    main()
