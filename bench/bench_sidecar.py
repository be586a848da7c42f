"""Sidecar against embedded: embeddings/s and round-trip latency, from Python.

One client process (pinned to core 0) drives the same `litee.Bonus` API on
three backends, measured in this one run:

- embedded: the engine in this process (the baseline);
- ipc: a litee-server (pinned to core 1, `--threads 1`) over `ipc://`;
- tcp: the same server over tcp loopback.

Throughput is embeddings/s observing unit-norm random rows in batches of B
(best of 5 windows: these machines are noisy). Latency is the round trip of
one `observe` at B = 1, p50 and p99 over --calls calls. Two floors are
measured next to it: a protocol `ping` to the same server, and a bare pyzmq
DEALER/ROUTER echo between two Python processes. Last, where one observe's
time goes over ipc (p50 of each part, B = 1 and B = 64): the client's
encoding and decoding timed in this process, the server's decoding, handler
and reply encoding from a traced request's `timings`, and the transport as
what is left of the round trip.

    python bench/bench_sidecar.py               # d = 256, B in {1, 16, 64}
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

import litee
from litee import _engine
from litee._client import RemoteEngine, decode_arrays, encode_embeddings, encode_request

ROOT = Path(__file__).resolve().parents[1]
BINARY = ROOT / "target" / "release" / "litee-server"


def pin(core: int) -> None:
    if hasattr(os, "sched_setaffinity") and core < os.cpu_count():
        os.sched_setaffinity(0, {core})


def start_server(ipc_path: str) -> tuple[subprocess.Popen, dict[str, str]]:
    process = subprocess.Popen(
        # One thread: the server has one core here (bench_threads.py measures --threads).
        [str(BINARY), "--bind", f"ipc://{ipc_path}", "--bind", "tcp://127.0.0.1:*", "--threads", "1"]
        + ["--log-format", "json"],
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: pin(1),
    )
    endpoints = {}
    for line in process.stderr:
        fields = json.loads(line)["fields"]
        if fields["message"] == "listening":
            endpoints[fields["endpoint"].split(":")[0]] = fields["endpoint"]
        if fields["message"] == "ready":
            break
    return process, endpoints


def throughput(bonus: litee.Bonus, pool: np.ndarray, batch: int, seconds: float, windows: int = 5) -> float:
    bonus.observe(pool[:batch])
    done, best = batch, 0.0
    for _ in range(windows):
        start, rows = time.perf_counter(), 0
        while done + batch <= len(pool) and time.perf_counter() - start < seconds / windows:
            bonus.observe(pool[done : done + batch])
            done, rows = done + batch, rows + batch
        if rows:
            best = max(best, rows / (time.perf_counter() - start))
    return best


def percentiles(samples: list[float]) -> tuple[float, float]:
    ordered = np.sort(np.asarray(samples)) * 1e6
    return float(np.percentile(ordered, 50)), float(np.percentile(ordered, 99))


def latency(call, calls: int) -> tuple[float, float]:
    for _ in range(200):
        call()
    samples = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        samples.append(time.perf_counter() - start)
    return percentiles(samples)


def ping_latency(address: str, calls: int) -> tuple[float, float]:
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.connect(address)
    seq = iter(range(1, 10**9))

    def ping():
        socket.send(encode_request("bench-ping", next(seq), "ping"))
        msgpack.unpackb(socket.recv())

    result = latency(ping, calls)
    socket.close(0)
    return result


def echo_server(address: str) -> None:
    pin(1)
    socket = zmq.Context().socket(zmq.ROUTER)
    socket.bind(address)
    while True:
        frames = socket.recv_multipart()
        if frames[-1] == b"stop":
            socket.send_multipart(frames)
            return
        socket.send_multipart(frames)


def echo_latency(address: str, calls: int) -> tuple[float, float]:
    server = multiprocessing.get_context("spawn").Process(target=echo_server, args=(address,), daemon=True)
    server.start()
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.connect(address)
    payload = b"x" * 100

    def echo():
        socket.send(payload)
        socket.recv()

    result = latency(echo, calls)
    socket.send(b"stop")
    socket.recv()
    server.join(10)
    socket.close(0)
    return result


def median_us(samples: list[float]) -> float:
    return float(np.median(samples)) * 1e6


def where_time_goes(address: str, pool: np.ndarray, batch: int, calls: int) -> dict[str, float]:
    """p50 of each part of one observe of `batch` rows, in µs."""
    engine = RemoteEngine(address, f"trace-{batch}", _engine.config(pool.shape[1]))
    rows = pool[:batch]
    parts: dict[str, list[float]] = {name: [] for name in ("encode", "unpack", "arrays", "call")}
    names = ("decode", "apply", "encode")
    for name in names:
        parts[f"server {name}"] = []
    for i in range(calls + 100):
        start = time.perf_counter()
        encode_request("bench", i, "observe", run=engine.run, embeddings=encode_embeddings(rows))
        encoded = time.perf_counter()
        reply = engine.call("observe", embeddings=encode_embeddings(rows), trace=True)
        called = time.perf_counter()
        packed = msgpack.packb(reply, use_bin_type=True)
        unpack_start = time.perf_counter()
        msgpack.unpackb(packed, raw=False)
        unpacked = time.perf_counter()
        decode_arrays(reply)
        done = time.perf_counter()
        if i < 100:
            continue  # warm-up
        for name, seconds in (
            ("encode", encoded - start),
            ("call", called - encoded),
            ("unpack", unpacked - unpack_start),
            ("arrays", done - unpacked),
        ):
            parts[name].append(seconds)
        for name in names:
            parts[f"server {name}"].append(reply["timings"][name] * 1e-9)
    p50 = {name: median_us(samples) for name, samples in parts.items()}
    server = sum(p50[f"server {name}"] for name in names)
    return {
        "client: encode the request": p50["encode"],
        "server: signature, header, retry rule, decode": p50["server decode"],
        "server: handler (checks, engine)": p50["server apply"],
        "server: encode the reply": p50["server encode"],
        "client: unpack the reply, read its arrays": p50["unpack"] + p50["arrays"],
        "transport both ways (what is left)": p50["call"] - p50["encode"] - p50["unpack"] - server,
        "one observe in all": p50["call"] + p50["arrays"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per backend and batch size")
    parser.add_argument("--calls", type=int, default=5000, help="round trips timed for latency")
    args = parser.parse_args()
    if not BINARY.exists():
        sys.exit(f"{BINARY} is missing: run scripts/setup.sh")
    pin(0)
    d = args.dim
    rng = np.random.default_rng(0)
    pool = rng.standard_normal((400_000, d))
    pool /= np.linalg.norm(pool, axis=1, keepdims=True)

    with tempfile.TemporaryDirectory() as tmp:
        process, endpoints = start_server(f"{tmp}/litee.sock")
        try:
            backends = {"embedded": "embedded", "ipc": endpoints["ipc"], "tcp": endpoints["tcp"]}
            print(f"litee {litee.__version__}, d = {d}; client on core 0, server on core 1; {os.cpu_count()} cores")
            print(f"\n{'B':>3}  {'backend':<9} {'embeddings/s':>13} {'vs embedded':>12}")
            table = {}
            for batch in args.batches:
                for name, backend in backends.items():
                    run = None if name == "embedded" else f"bench-{name}-{batch}"
                    with litee.Bonus(d, backend=backend, run=run) as bonus:
                        rate = throughput(bonus, pool, batch, args.seconds)
                    table[batch, name] = rate
                    ratio = rate / table[batch, "embedded"]
                    print(f"{batch:>3}  {name:<9} {rate:>13,.0f} {ratio:>11.2f}x", flush=True)
            print(f"\nround trip at B = 1 over {args.calls} calls (us)")
            print(f"{'what':<28} {'p50':>8} {'p99':>8}")
            one = pool[:1]
            rows = {}
            for name, backend in backends.items():
                run = None if name == "embedded" else f"latency-{name}"
                with litee.Bonus(d, backend=backend, run=run) as bonus:
                    rows[f"observe, {name}"] = latency(lambda b=bonus: b.observe(one), args.calls)
            rows["protocol ping, ipc"] = ping_latency(endpoints["ipc"], args.calls)
            rows["protocol ping, tcp"] = ping_latency(endpoints["tcp"], args.calls)
            rows["bare pyzmq echo, ipc"] = echo_latency(f"ipc://{tmp}/echo.sock", args.calls)
            for what, (p50, p99) in rows.items():
                print(f"{what:<28} {p50:>8.1f} {p99:>8.1f}")
            breakdown = {b: where_time_goes(endpoints["ipc"], pool, b, min(args.calls, 2000)) for b in (1, 64)}
        finally:
            process.terminate()
            process.wait(30)

    print("\n| B | embedded | ipc | tcp | ipc / embedded | tcp / embedded |")
    print("|---|---|---|---|---|---|")
    for batch in args.batches:
        e, i, t = (table[batch, n] for n in ("embedded", "ipc", "tcp"))
        print(f"| {batch} | {e:,.0f} | {i:,.0f} | {t:,.0f} | {i / e:.2f}x | {t / e:.2f}x |")
    print("\n| round trip at B = 1 | p50 (us) | p99 (us) |")
    print("|---|---|---|")
    for what, (p50, p99) in rows.items():
        print(f"| {what} | {p50:.1f} | {p99:.1f} |")
    print("\n| where one observe's time goes, ipc (p50, us) | B = 1 | B = 64 |")
    print("|---|---|---|")
    for part in breakdown[1]:
        print(f"| {part} | {breakdown[1][part]:.1f} | {breakdown[64][part]:.1f} |")


if __name__ == "__main__":
    main()
