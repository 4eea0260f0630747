"""Clients for `bridge serve`.

:class:`PolicyClient` speaks the protocol with only ``websockets`` and ``msgpack`` (what a robot PC
has), with the same surface as openpi-client's ``WebsocketClientPolicy`` (``infer(obs) -> dict``,
``get_server_metadata()``, ``reset()``) so either can be used.  :class:`RemotePolicy` turns any such
client into an object with the policy step interface, so :func:`bridge.runtime.loop.run_episode`
drives a remote policy exactly as it drives a local one.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from bridge.errors import BridgeError
from bridge.policy.interface import PolicyOutput, step_each
from bridge.runtime import protocol


class ServerError(BridgeError):
    """The server answered a request with an error (a text frame)."""


def _uri(host: str, port: int | None) -> str:
    uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
    if port is not None:
        uri += f":{port}"
    return uri


class PolicyClient:
    """Blocking websocket client: connect, read the metadata, then request/reply."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = 8000, token: str | None = None,
                 open_timeout: float = 10.0, max_size: int | None = 64 * 1024 * 1024):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        self.uri = _uri(host, port)
        headers = {"Authorization": f"Api-Key {token}"} if token else None
        kwargs = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}  # websockets >= 16
        try:
            self._ws = connect(self.uri, additional_headers=headers, compression=None, max_size=max_size,
                               open_timeout=open_timeout, **kwargs)
        except InvalidStatus as e:
            code = e.response.status_code
            raise BridgeError(f"server at {self.uri} refused the connection (HTTP {code}"
                              f"{': wrong or missing token' if code == 401 else ''})") from None
        except OSError as e:
            raise BridgeError(f"cannot reach a policy server at {self.uri}: {e}") from None
        self.metadata = protocol.keys_to_str(protocol.unpackb(self._ws.recv()))

    def get_server_metadata(self) -> dict:
        return self.metadata

    def _request(self, msg: dict) -> dict:
        self._ws.send(protocol.packb(msg))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise ServerError(f"server at {self.uri}: {reply}")
        return protocol.keys_to_str(protocol.unpackb(reply))

    def infer(self, obs: dict) -> dict:
        """Send one observation frame (or ``{"window": ..., "timestamp": t}``); return the reply map."""
        return self._request(obs)

    def reset(self, seed: int | None = None) -> None:
        """Clear this connection's policy state and history on the server (and seed its sampler)."""
        msg = {"reset": True}
        if seed is not None:
            msg["seed"] = int(seed)
        self._request(msg)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class InferenceClient(Protocol):
    """What :class:`RemotePolicy` needs of a client: ours, or openpi-client's ``WebsocketClientPolicy``."""

    def infer(self, obs: dict) -> dict: ...

    def get_server_metadata(self) -> dict: ...


class RemotePolicy:
    """The :class:`~bridge.policy.interface.Policy` over a client (ours or openpi-client's ``WebsocketClientPolicy``).

    ``step`` sends the ready window (the loop keeps the history locally at the full frame rate),
    so the server-side result equals a local step on the same window.
    """

    def __init__(self, client: InferenceClient):
        self.client = client

    @classmethod
    def connect(cls, url: str, token: str | None = None) -> RemotePolicy:
        return cls(PolicyClient(url, port=None, token=token))

    @property
    def metadata(self) -> dict:
        return self.client.get_server_metadata()

    def fork(self) -> RemotePolicy:
        raise BridgeError("a RemotePolicy is one session on its server: connect another client for another stream")

    def reset(self, seed: int | None = None) -> None:
        msg = {"reset": True}
        if seed is not None:
            msg["seed"] = int(seed)
        if isinstance(self.client, PolicyClient):
            self.client._request(msg)
        else:  # openpi-client's reset() is local only: send ours through infer
            self.client.infer(msg)

    @classmethod
    def step_batch(cls, policies: Sequence[RemotePolicy], windows: Sequence[Mapping[str, np.ndarray]],
                   ts: Sequence[float]) -> list[PolicyOutput]:
        """One request per session (each stream is its own connection)."""
        return step_each(policies, windows, ts)

    def step(self, window: Mapping[str, np.ndarray], t: float) -> PolicyOutput:
        win = {k: np.asarray(v) for k, v in window.items()}
        return protocol.reply_to_output(self.client.infer({"window": win, "timestamp": float(t)}))

    def close(self) -> None:
        if isinstance(self.client, PolicyClient):  # openpi-client's closes its socket when collected
            self.client.close()
