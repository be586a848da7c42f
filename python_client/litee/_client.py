"""The sidecar backend: the engine's methods, answered by a litee-server.

`RemoteEngine` has the methods of the in-process `litee._engine.Engine`, so
`litee.Bonus` runs on either unchanged. Requests follow protocol/PROTOCOL.md:
MessagePack maps over a ZeroMQ DEALER socket, one request in flight at a
time, retried with the same `seq` after a timeout on a fresh socket (the
"lazy pirate" pattern); the server answers a retry with its first reply, so
nothing is applied twice.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from typing import Any

import msgpack
import numpy as np
import zmq

from litee import _engine
from litee._arrays import refusal
from litee._bonus import ServerUnavailable

PROTOCOL_VERSION = 1


def encode_config(config: dict[str, Any]) -> dict[str, Any]:
    """A config as the protocol writes it: every field, checked, in the protocol's order."""
    return _engine.config(**config)


def encode_embeddings(embeddings: np.ndarray) -> dict[str, Any]:
    """A float32/float64 array as the protocol's embeddings map; (d,) is sent as (1, d)."""
    rows = embeddings.reshape(1, -1) if embeddings.ndim == 1 else embeddings
    dtype = "<f4" if rows.dtype == np.float32 else "<f8"
    data = np.ascontiguousarray(rows, dtype=dtype)
    # A flat view of the array's own buffer: MessagePack writes it as bin without a copy.
    flat = memoryview(data.reshape(-1).view(np.uint8))
    return {"dtype": "f32" if dtype == "<f4" else "f64", "shape": list(data.shape), "data": flat}


def encode_flags(flags: np.ndarray | None) -> dict[str, Any] | None:
    """A bool array as the protocol's flags map (one byte per row), or None."""
    if flags is None:
        return None
    return {"shape": list(flags.shape), "data": np.ascontiguousarray(flags, dtype=np.uint8).tobytes()}


# A request's fields after its header, in the order the protocol writes them.
FIELD_ORDER = ("run", "config", "embeddings", "env_ids", "state", "observed", "episode_ends", "generation", "trace")


def encode_request(client: str, seq: int, op: str, **fields: Any) -> bytes:
    """One request's bytes: the header, then the op's fields in the protocol's order."""
    message: dict[str, Any] = {"v": PROTOCOL_VERSION, "client": client, "seq": seq, "op": op}
    for name in FIELD_ORDER:
        if fields.get(name) is not None:
            message[name] = fields[name]
    return msgpack.packb(message, use_bin_type=True)


def auth_key_from(auth_key: str | bytes | None) -> bytes | None:
    """The key requests are signed with: `auth_key`, else the first key of LITEE_AUTH_KEY, else none."""
    if auth_key is None:
        variable = os.environ.get(_engine.AUTH_KEY_VARIABLE)
        auth_key = variable.split(",")[0].strip() if variable else None
    if isinstance(auth_key, str):
        auth_key = auth_key.encode()
    return auth_key


def decode_arrays(reply: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (variance, bonus, reward) arrays of an observe or query reply."""
    return tuple(np.frombuffer(reply[name], dtype="<f8").astype(np.float64) for name in ("variance", "bonus", "reward"))


class RemoteEngine:
    """One run on a litee-server, with the in-process engine's methods.

    Args:
        address: the server's endpoint, ``tcp://HOST:PORT`` or ``ipc://PATH``.
        run: the run's name; clients naming the same run share its state.
        config: the run's config (creates the run, or attaches to it if it
            exists with the same config); None attaches to an existing run.
        timeout: seconds to wait for each reply before retrying.
        retries: how many times a request is sent again before giving up.
        auth_key: the key to sign requests with, for a server started with
            one; default: the first key in LITEE_AUTH_KEY, if set.

    Thread-safe: one request is in flight at a time.
    """

    def __init__(
        self,
        address: str,
        run: str,
        config: dict[str, Any] | None,
        timeout: float = 5.0,
        retries: int = 2,
        auth_key: str | bytes | None = None,
    ) -> None:
        if not isinstance(run, str) or not run:
            raise refusal(
                "invalid_backend", "a sidecar backend needs a run name: Bonus(..., backend=address, run='name')"
            )
        self.address = address
        self.run = run
        self.timeout = float(timeout)
        self.retries = int(retries)
        self._auth_key = auth_key_from(auth_key)
        self._client = f"{os.getpid()}-{uuid.uuid4().hex}"
        self._seq = 0
        self._lock = threading.Lock()
        self._pid = os.getpid()
        self._socket: zmq.Socket | None = None
        # Every later request names the run's generation, so the server
        # refuses it (run_replaced, run_closed) if the run is no longer this one.
        self._generation: int | None = None
        reply = self.call("open", config=config)
        self._config = dict(reply["config"])
        self._generation = reply.get("generation")

    def _connect(self) -> zmq.Socket:
        socket = zmq.Context.instance().socket(zmq.DEALER)
        socket.setsockopt(zmq.LINGER, 0)
        # A blocking receive with a timeout answers sooner than poll + recv.
        socket.setsockopt(zmq.RCVTIMEO, max(1, round(self.timeout * 1000)))
        socket.connect(self.address)
        return socket

    def _drop_socket(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def call(self, op: str, **fields: Any) -> dict[str, Any]:
        """Sends one request and returns its reply; raises LiteeError on a refusal."""
        fields.setdefault("run", self.run)
        fields.setdefault("generation", self._generation)
        with self._lock:
            if self._pid != os.getpid():  # a forked child must not share the parent's socket
                self._socket, self._pid = None, os.getpid()
                self._client = f"{os.getpid()}-{uuid.uuid4().hex}"
            self._seq += 1
            payload = encode_request(self._client, self._seq, op, **fields)
            for _ in range(self.retries + 1):
                if self._socket is None:
                    self._socket = self._connect()
                # Copied into the message: for the sizes requests have (up to
                # megabytes), pyzmq's zero-copy send costs more than the copy.
                if self._auth_key is None:
                    self._socket.send(payload)
                else:  # signed afresh on each try: the signature's time is checked
                    frame = _engine.sign_request(self._auth_key, payload, time.time_ns() // 1_000_000)
                    self._socket.send_multipart([payload, frame])
                reply = self._await(self._seq)
                if reply is not None:
                    break
                self._drop_socket()
            else:
                raise ServerUnavailable(
                    f"no reply from litee-server at {self.address} to {op!r} after {self.retries + 1} tries of "
                    f"{self.timeout:g} s; is it running? Start one with `litee-server --bind {self.address}` "
                    f"or `python -m litee serve --bind {self.address}`"
                )
        if not reply.get("ok"):
            error = reply.get("error") or {}
            raise refusal(error.get("code", "unknown"), error.get("message", "the server refused the request"))
        return reply

    def _await(self, seq: int) -> dict[str, Any] | None:
        """The reply to `seq`, skipping late replies to earlier tries; None on timeout."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                reply = msgpack.unpackb(self._socket.recv(), raw=False)
            except zmq.Again:
                return None
            if isinstance(reply, dict) and reply.get("seq") == seq:
                return reply
            if time.monotonic() > deadline:
                return None

    def observe(self, embeddings: np.ndarray, env_ids: np.ndarray | None = None):
        return self._bonuses("observe", embeddings, env_ids)

    def query(self, embeddings: np.ndarray, env_ids: np.ndarray | None = None):
        return self._bonuses("query", embeddings, env_ids)

    def _bonuses(self, op: str, embeddings: np.ndarray, env_ids: np.ndarray | None):
        if embeddings.ndim not in (1, 2):
            raise refusal(
                "bad_embeddings", f"embeddings must be 1-D (d,) or 2-D (B, d), got {embeddings.ndim} dimensions"
            )
        ids = None if env_ids is None else env_ids.tolist()
        return decode_arrays(self.call(op, embeddings=encode_embeddings(embeddings), env_ids=ids))

    def observe_rollout(
        self,
        embeddings: np.ndarray,
        observed: np.ndarray | None = None,
        episode_ends: np.ndarray | None = None,
        env_ids: np.ndarray | None = None,
    ):
        reply = self.call(
            "observe_rollout",
            embeddings=encode_embeddings(embeddings),
            env_ids=None if env_ids is None else env_ids.tolist(),
            observed=encode_flags(observed),
            episode_ends=encode_flags(episode_ends),
        )
        # The server accepted it, so the embeddings are (steps, envs, d).
        return tuple(values.reshape(embeddings.shape[:2]) for values in decode_arrays(reply))

    def end_episodes(self, env_ids: np.ndarray) -> None:
        self.call("end_episodes", env_ids=env_ids.tolist())

    def config(self) -> dict[str, Any]:
        return dict(self._config)

    def stats(self) -> dict[str, Any]:
        return self.call("stats")["stats"]

    def export_state(self) -> bytes:
        return self.call("export_state")["state"]

    def import_state(self, state: bytes) -> None:
        reply = self.call("import_state", state=state)
        self._config, self._generation = dict(reply["config"]), reply.get("generation")

    def snapshot(self) -> None:
        self.call("snapshot")

    def close(self) -> None:
        with self._lock:
            self._drop_socket()
