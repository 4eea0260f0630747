"""`bridge serve`: a policy behind openpi's websocket protocol.

The server is thin: it authenticates, decodes, keeps one session (policy state + observation
history) per connection, runs the policy step and encodes the reply.  Wire format: see
:mod:`bridge.runtime.protocol` and docs/runtime.md.

Messages a client may send (msgpack maps):

- an observation frame (the sim/robot observation keys, ``timestamp`` in seconds): pushed into the
  connection's :class:`ObsHistory`, then the policy runs on the window;
- ``{"window": {...}, "timestamp": t}``: a ready window (what `RemotePolicy` sends);
- ``{"reset": true}`` (or openpi-style ``{"__ctrl__": "reset"}``): clears this connection's state.

Security: binds 127.0.0.1 by default; any other address requires a token, which clients send as
``Authorization: Api-Key <token>`` (openpi-client's ``api_key``) or ``Bearer <token>``;
connections without it are refused with HTTP 401 before the websocket opens.  ``GET /healthz``
answers 200 without a token (it reveals nothing).  Frames above ``max_message_bytes`` get a text
error and the connection keeps going; frames far above it (4x) are cut by the websocket layer
(close code 1009).  One connection's bad input never affects another's.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from bridge import __version__
from bridge.atomic_io import json_default
from bridge.errors import BridgeError, ConfigError, DataError
from bridge.policy.interface import Policy
from bridge.runtime import protocol
from bridge.runtime.history import HistoryConfig, ObsHistory, check_frame, history_config_for

log = logging.getLogger("bridge.runtime.server")

PROTOCOL = "openpi-msgpack-numpy"
REPLY_KEYS = ("actions", "timestamps", "expert", "gate", "mask", "stiffness", "damping", "server_timing")


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine can reach (127.0.0.0/8, ::1, 'localhost')."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a hostname other than localhost may resolve anywhere


def check_bind(host: str, token: str | None) -> None:
    """The bind rule: off loopback a token is mandatory."""
    if not is_loopback(host) and not token:
        raise ConfigError(f"refusing to serve on {host!r} without a token: pass --token "
                          "(clients send 'Authorization: Api-Key <token>') or bind 127.0.0.1")
    if token is not None and len(token) < 8:
        raise ConfigError("token must be at least 8 characters")


def token_ok(header: str | None, token: str | None) -> bool:
    if not token:
        return True
    if not header:
        return False
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() not in ("api-key", "bearer"):
        return False
    return hmac.compare_digest(value.strip().encode(), token.encode())


def fork_policy(policy: Policy) -> Policy:
    """An independent per-connection copy of a policy that shares its weights, freshly reset."""
    p = policy.fork()
    p.reset()
    return p


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int = 8 * 1024 * 1024
    history: HistoryConfig | None = None  # None: the served policy's own window

    def __post_init__(self) -> None:
        check_bind(self.host, self.token)
        if self.max_message_bytes < 1024:
            raise ConfigError(f"max_message_bytes must be at least 1024, got {self.max_message_bytes}")


class Session:
    """One connection's state: its own policy copy and observation history."""

    def __init__(self, policy: Policy, history_cfg: HistoryConfig):
        self.policy = fork_policy(policy)
        self.history = ObsHistory(history_cfg)
        self.requests = 0

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed=seed)
        self.history.reset()

    def handle(self, msg: dict) -> dict:
        """Decode one request into a policy step (runs in the worker thread)."""
        if not isinstance(msg, dict):
            raise DataError(f"request must be a map, got {type(msg).__name__}")
        msg = protocol.keys_to_str(msg)
        if msg.get("reset") is True or msg.get("__ctrl__") == "reset":
            seed = msg.get("seed")
            if seed is not None and not isinstance(seed, int):
                raise DataError(f"reset 'seed' must be an integer, got {seed!r}")
            self.reset(seed)
            return {"reset": True, "__ack__": "reset"}
        if "__ctrl__" in msg:
            return {"__ack__": "ignored"}
        if "window" in msg:
            window = msg["window"]
            if not isinstance(window, dict):
                raise DataError("'window' must be a map of arrays")
            window = protocol.keys_to_str(window)  # the policy checks it against its observation keys
            t = float(msg.get("timestamp", 0.0))
        else:
            check_frame(msg, where="observation")
            t = self.history.push(msg)
            window = self.history.window()
        if not np.isfinite(t):
            raise DataError("observation 'timestamp' is not finite")
        self.requests += 1
        w0 = time.perf_counter()
        out = self.policy.step(window, t)
        return protocol.output_to_reply(out, infer_ms=(time.perf_counter() - w0) * 1000.0)


def policy_metadata(policy: Policy) -> dict:
    """What the policy states about itself (a BridgePolicy: its window, every observation key with
    its shape, the experts' gains and the switching rule)."""
    return dict(policy.metadata)


def _plain(obj):
    return json.loads(json.dumps(obj, default=json_default))


class PolicyServer:
    """Serves one loaded policy to any number of connections (steps run one at a time)."""

    def __init__(self, policy: Policy, config: ServerConfig | None = None, metadata: dict | None = None):
        self.policy = policy
        self.config = config or ServerConfig()
        self.history = self.config.history or history_config_for(policy)
        meta = policy_metadata(policy)
        meta.update(metadata or {})
        meta.update({"server": "bridge-policy", "version": __version__, "protocol": PROTOCOL,
                     "max_message_bytes": self.config.max_message_bytes, "reply_keys": list(REPLY_KEYS),
                     "history": self.history.to_dict()})
        self.metadata = _plain(meta)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bridge-policy")
        self.port: int | None = None
        self.connections = 0
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    # -- http side ---------------------------------------------------------------------------
    def _process_request(self, connection, request):
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if not token_ok(request.headers.get("Authorization"), self.config.token):
            log.warning("refused unauthenticated connection from %s", getattr(connection, "remote_address", "?"))
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        return None

    # -- websocket side ----------------------------------------------------------------------
    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.connections += 1
        session = Session(self.policy, self.history)
        loop = asyncio.get_running_loop()
        limit = self.config.max_message_bytes
        try:
            await ws.send(protocol.packb(self.metadata))
            while True:
                data = await ws.recv()
                try:
                    if isinstance(data, str):
                        raise DataError("expected a binary msgpack frame, got a text frame")
                    msg = protocol.unpackb(data, max_bytes=limit)
                    reply = await loop.run_in_executor(self._executor, session.handle, msg)
                    await ws.send(protocol.packb(reply))
                except BridgeError as e:
                    await ws.send(f"error: {e}")
                except ConnectionClosed:
                    raise
                except Exception as e:  # the policy failed: report, keep the server up
                    log.exception("policy step failed")
                    await ws.send(f"error: policy step failed: {type(e).__name__}: {e}")
        except ConnectionClosed:
            pass

    async def serve(self, ready: threading.Event | None = None) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, self.config.host, self.config.port, process_request=self._process_request,
                         max_size=4 * self.config.max_message_bytes, compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving on ws://%s:%d", self.config.host, self.port)
            if ready is not None:
                ready.set()
            await self._stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    # -- background use (tests, benchmarks, `bridge run` without --server) ---------------------
    def start(self, timeout: float = 10.0) -> PolicyServer:
        ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve(ready)), name="bridge-serve",
                                        daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise BridgeError(f"policy server did not start on {self.config.host}:{self.config.port} "
                              f"within {timeout} s")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        self._executor.shutdown(wait=False)

    @property
    def url(self) -> str:
        return f"ws://{self.config.host}:{self.port}"

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
