"""Sidecar against embedded: embeddings/s and round-trip latency, from Python.

One client process (pinned to core 0) drives the same `litee.Bonus` API on
three backends, measured in this one run:

- embedded: the engine in this process (the baseline);
- ipc: a litee-server (pinned to core 1, `--threads 1`) over `ipc://`;
- tcp: the same server over tcp loopback.

Throughput is embeddings/s observing unit-norm random rows in batches of B,
each backend's best of 5 windows; the backends take turns window by window,
so a change in the machine's speed (these machines are noisy) falls on all
of them alike. Latency is the round trip of one `observe` at B = 1, p50 and
p99 over --calls calls, the observes and the protocol pings below taking
turns in the same way; with them, a vector step of 8 sub-envs in episode
scope that ends an episode, as the wrappers send it (one `observe_rollout`)
and as two messages (`observe`, then `end_episodes`). Floors are measured
next to it: a protocol `ping` to the same server through litee's client (the
same path an observe takes, without the batch), the same ping sent with
pyzmq and msgpack, and a bare pyzmq DEALER/ROUTER echo between two Python
processes. Last, where one observe's time goes over ipc (p50 of
each part, B = 1 and B = 64), from traced requests: the client's reading of
the array, encoding and decoding (timed by the client, in Rust), the
server's decoding, handler and reply encoding (its `timings`), and the
transport as what is left of the round trip.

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

from stats import machine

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


class Feed:
    """One backend's bonus and its place in the pool: each observes fresh rows."""

    def __init__(self, bonus: litee.Bonus, pool: np.ndarray, batch: int):
        self.bonus, self.pool, self.batch = bonus, pool, batch
        bonus.observe(pool[:batch])
        self.done = batch

    def window(self, seconds: float) -> float:
        """Embeddings/s over one window of `seconds`."""
        start, rows = time.perf_counter(), 0
        while self.done + self.batch <= len(self.pool) and time.perf_counter() - start < seconds:
            self.bonus.observe(self.pool[self.done : self.done + self.batch])
            self.done, rows = self.done + self.batch, rows + self.batch
        return rows / (time.perf_counter() - start)


def interleaved_throughput(feeds: dict[str, Feed], seconds: float, windows: int = 5) -> dict[str, float]:
    """Each backend's best window; the backends take turns, so a change in the
    machine's speed falls on all of them alike."""
    best = dict.fromkeys(feeds, 0.0)
    for _ in range(windows):
        for name, feed in feeds.items():
            best[name] = max(best[name], feed.window(seconds / windows))
    return best


def percentiles(samples: list[float]) -> tuple[float, float]:
    ordered = np.sort(np.asarray(samples)) * 1e6
    return float(np.percentile(ordered, 50)), float(np.percentile(ordered, 99))


def latency(call, calls: int) -> tuple[float, float]:
    return interleaved_latency({"call": call}, calls)["call"]


def interleaved_latency(calls_by_name: dict, calls: int, rounds: int = 5) -> dict[str, tuple[float, float]]:
    """p50 and p99 of each call, taken in turns of calls/rounds each, so the
    ratios between them hold however the machine's speed moves."""
    for call in calls_by_name.values():
        for _ in range(200):
            call()
    samples: dict[str, list[float]] = {name: [] for name in calls_by_name}
    for _ in range(rounds):
        for name, call in calls_by_name.items():
            for _ in range(calls // rounds):
                start = time.perf_counter()
                call()
                samples[name].append(time.perf_counter() - start)
    return {name: percentiles(values) for name, values in samples.items()}


VECTOR_ENVS = 8


def vector_step_names(where: str) -> tuple[str, str]:
    """The latency rows of vector_step_calls: one call, then two."""
    return (
        f"vector step of {VECTOR_ENVS} ending an episode, {where}: 1 call",
        f"the same as observe, then end_episodes, {where}",
    )


def vector_step_calls(bonus: litee.Bonus, rows: np.ndarray, where: str) -> dict:
    """A vector step of VECTOR_ENVS sub-envs in episode scope that ends sub-env 0's episode, sent
    as the wrappers send it (a one-step observe_rollout) and as they did before (an observe, then
    an end_episodes)."""
    ids, ends = np.arange(VECTOR_ENVS, dtype=np.uint64), np.zeros((1, VECTOR_ENVS), dtype=bool)
    ends[0, 0] = True

    def one_call() -> None:
        bonus.observe_rollout(rows[None], None, ends, ids)

    def two_calls() -> None:
        bonus.observe(rows, ids)
        bonus.end_episodes(ids[:1])

    return dict(zip(vector_step_names(where), (one_call, two_calls)))


def ping_latency(address: str, calls: int) -> tuple[float, float]:
    """A protocol ping sent with pyzmq and msgpack (the protocol's header, nothing else)."""
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.connect(address)
    seq = iter(range(1, 10**9))

    def ping():
        socket.send(msgpack.packb({"v": 1, "client": "bench-ping", "seq": next(seq), "op": "ping"}))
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
        # A reply the size of an observe's at B = 64 or less, whatever came in.
        socket.send_multipart([*frames[:-1], frames[-1][:1600]])


def echo_latency(address: str, calls: int, sizes: dict[str, int]) -> dict[str, tuple[float, float]]:
    """The bare pyzmq round trip of a message of each size (the reply at most 1,600 bytes, as an observe's)."""
    server = multiprocessing.get_context("spawn").Process(target=echo_server, args=(address,), daemon=True)
    server.start()
    socket = zmq.Context.instance().socket(zmq.DEALER)
    socket.connect(address)
    result = {}
    for name, size in sizes.items():
        payload = b"x" * size

        def echo(payload: bytes = payload) -> None:
            socket.send(payload)
            socket.recv()

        result[name] = latency(echo, calls)
    socket.send(b"stop")
    socket.recv()
    server.join(10)
    socket.close(0)
    return result


def median_us(samples: list[float]) -> float:
    return float(np.median(samples)) * 1e6


def where_time_goes(address: str, pool: np.ndarray, batch: int, calls: int) -> dict[str, float]:
    """p50 of each part of one observe of `batch` rows, in µs, from traced requests."""
    engine = _engine.Remote(address, f"trace-{batch}", _engine.config(pool.shape[1]))
    rows = pool[:batch]
    client, server = ("read", "encode", "decode"), ("decode", "apply", "encode")
    parts: dict[str, list[float]] = {"call": []}
    parts.update({f"client {name}": [] for name in client})
    parts.update({f"server {name}": [] for name in server})
    for i in range(calls + 100):
        start = time.perf_counter()
        reply = engine.call("observe", rows, trace=True)
        seconds = time.perf_counter() - start
        if i < 100:
            continue  # warm-up
        parts["call"].append(seconds)
        for side, names in (("client", client), ("server", server)):
            timings = reply[side] if side == "client" else reply["timings"]
            for name in names:
                parts[f"{side} {name}"].append(timings[name] * 1e-9)
    p50 = {name: median_us(samples) for name, samples in parts.items()}
    inside = sum(value for name, value in p50.items() if name != "call")
    return {
        "client: read the array, build the request": p50["client read"],
        "client: encode the request": p50["client encode"],
        "server: signature, header, retry rule, decode": p50["server decode"],
        "server: handler (checks, engine)": p50["server apply"],
        "server: encode the reply": p50["server encode"],
        "client: decode the reply": p50["client decode"],
        "transport both ways (what is left)": p50["call"] - inside,
        "one call in all": p50["call"],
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
            print(f"{machine()}\nlitee {litee.__version__}, d = {d}; client on core 0, server on core 1")
            print(f"\n{'B':>3}  {'backend':<9} {'embeddings/s':>13} {'vs embedded':>12}")
            table = {}
            for batch in args.batches:
                runs = {name: None if name == "embedded" else f"bench-{name}-{batch}" for name in backends}
                bonuses = {name: litee.Bonus(d, backend=backend, run=runs[name]) for name, backend in backends.items()}
                feeds = {name: Feed(bonus, pool, batch) for name, bonus in bonuses.items()}
                rates = interleaved_throughput(feeds, args.seconds)
                for name, bonus in bonuses.items():
                    bonus.close()
                    table[batch, name] = rates[name]
                    ratio = rates[name] / rates["embedded"]
                    print(f"{batch:>3}  {name:<9} {rates[name]:>13,.0f} {ratio:>11.2f}x", flush=True)
            print(f"\nround trip at B = 1 over {args.calls} calls (us), observes and pings taking turns")
            print(f"{'what':<52} {'p50':>8} {'p99':>8}")
            one = pool[:1]
            bonuses = {
                name: litee.Bonus(d, backend=backend, run=None if name == "embedded" else f"latency-{name}")
                for name, backend in backends.items()
            }
            config = _engine.config(d)
            remotes = {name: _engine.Remote(endpoints[name], f"ping-{name}", config) for name in ("ipc", "tcp")}
            calls = {f"observe, {name}": lambda b=bonus: b.observe(one) for name, bonus in bonuses.items()}
            calls.update({f"protocol ping, {name}": remote.ping for name, remote in remotes.items()})
            episodic = {
                name: litee.Bonus(d, scope="episode", backend=backends[name], run=runs)
                for name, runs in (("embedded", None), ("ipc", "vector-step"))
            }
            for name, bonus in episodic.items():
                calls.update(vector_step_calls(bonus, pool[:VECTOR_ENVS], name))
            rows = interleaved_latency(calls, args.calls)
            for bonus in [*bonuses.values(), *episodic.values()]:
                bonus.close()
            rows["ping by pyzmq + msgpack, ipc"] = ping_latency(endpoints["ipc"], args.calls)
            request_bytes = {"bare pyzmq echo, ipc": 100}
            for b in (16, 64):
                request_bytes[f"bare pyzmq echo, ipc, {b * d * 8:,} B (a B = {b} request)"] = b * d * 8
            rows.update(echo_latency(f"ipc://{tmp}/echo.sock", args.calls, request_bytes))
            for what, (p50, p99) in rows.items():
                print(f"{what:<52} {p50:>8.1f} {p99:>8.1f}")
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
    ping, engine_one = rows["protocol ping, ipc"][0], rows["observe, embedded"][0]
    print(f"\ngoal: B = 1 observe p50 / ping p50, ipc {rows['observe, ipc'][0] / ping:.2f}x (<= 1.3x);", end=" ")
    # An observe is at least a ping plus the engine's own time.
    print(f"bound here (ping + embedded observe) / ping: {(ping + engine_one) / ping:.2f}x")
    if 64 in args.batches:
        batch_us = 64 / table[64, "embedded"] * 1e6
        echo = rows[f"bare pyzmq echo, ipc, {64 * d * 8:,} B (a B = 64 request)"][0]
        print(f"goal: B = 64 ipc / embedded {table[64, 'ipc'] / table[64, 'embedded']:.2f}x (>= 0.85x);", end=" ")
        # At best a batch costs the engine's time plus moving its bytes.
        print(f"bound here engine / (engine + bare echo of its bytes): {batch_us / (batch_us + echo):.2f}x")
    for where in ("embedded", "ipc"):
        one_call, two_calls = (rows[name][0] for name in vector_step_names(where))
        print(f"a vector step that ends an episode, {where}, p50: 1 call / 2 calls {one_call / two_calls:.2f}x")
    print("\n| where one observe's time goes, ipc (p50, us) | B = 1 | B = 64 |")
    print("|---|---|---|")
    for part in breakdown[1]:
        print(f"| {part} | {breakdown[1][part]:.1f} | {breakdown[64][part]:.1f} |")


if __name__ == "__main__":
    main()
