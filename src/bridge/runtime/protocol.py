"""The wire format of `bridge serve`: openpi's websocket + msgpack-numpy protocol.

Every binary frame is one msgpack object.  numpy arrays travel as maps
``{"__ndarray__": True, "data": <raw bytes, C order>, "dtype": <numpy dtype.str, e.g. "<f4">,
"shape": [..]}`` and numpy scalars as ``{"__npgeneric__": True, "data": <python value>,
"dtype": <str>}`` (map keys are msgpack *bytes*, as openpi's client writes them; we accept str keys
too).  The server sends its metadata map first, then answers each observation map with an action
map; an error is a *text* frame (openpi's client raises on text).  Object, void and complex dtypes
are refused both ways: nothing on the wire can make the server build Python objects.

This module is written from the protocol description; it depends only on msgpack, numpy and the
light policy interface (``PolicyOutput``, ``Gains``), so that a robot PC needs nothing else.
"""

from __future__ import annotations

import msgpack
import numpy as np

from bridge.control.gains import Gains
from bridge.errors import DataError
from bridge.policy.interface import PolicyOutput

_ND, _NG = b"__ndarray__", b"__npgeneric__"
_REFUSED_KINDS = ("V", "O", "c")


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
        return {_ND: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise TypeError(f"cannot send scalars of dtype {obj.dtype}")
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send objects of type {type(obj).__name__}")


def _get(obj: dict, key: bytes):
    if key in obj:
        return obj[key]
    return obj.get(key.decode())


def _decode(obj: dict):
    if _get(obj, _ND) is not None:
        dtype = np.dtype(_get(obj, b"dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise DataError(f"array dtype {dtype} is not accepted")
        shape = tuple(int(d) for d in _get(obj, b"shape"))
        data = _get(obj, b"data")
        if not isinstance(data, (bytes, bytearray)):
            raise DataError("array data must be bytes")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise DataError(f"array of shape {shape} dtype {dtype} needs {int(np.prod(shape)) * dtype.itemsize} "
                            f"bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _get(obj, _NG) is not None:
        dtype = np.dtype(_get(obj, b"dtype"))
        if dtype.kind in _REFUSED_KINDS:
            raise DataError(f"scalar dtype {dtype} is not accepted")
        return dtype.type(_get(obj, b"data"))
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes, max_bytes: int | None = None):
    """Decode one frame; raise DataError (one line) on anything that is not valid msgpack-numpy."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DataError("expected a binary msgpack frame, got text")
    if max_bytes is not None and len(data) > max_bytes:
        raise DataError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        return msgpack.unpackb(data if isinstance(data, bytes) else bytes(data), object_hook=_decode, raw=False,
                               strict_map_key=False)
    except DataError:
        raise
    except Exception as e:  # msgpack's ExtraData/FormatError/ValueError/TypeError...
        raise DataError(f"malformed msgpack message: {type(e).__name__}: {e}") from None


def keys_to_str(d: dict) -> dict:
    """openpi's client packs str keys; tolerate bytes keys from other msgpack writers."""
    return {(k.decode() if isinstance(k, bytes) else k): v for k, v in d.items()}


def output_to_reply(out: PolicyOutput, infer_ms: float | None = None) -> dict:
    """Policy output -> the action map sent to clients (openpi's ``actions`` + BRIDGE's extras)."""
    reply = {
        "actions": np.asarray(out.actions, dtype=np.float32),
        "timestamps": np.asarray(out.timestamps, dtype=np.float64),
        "expert": str(out.expert),
        "gate": np.asarray(out.gate, dtype=np.float32),
        "mask": np.asarray(out.mask, dtype=bool),
    }
    if out.gains is not None:
        reply["stiffness"] = np.asarray(out.gains.stiffness, dtype=np.float64)
        reply["damping"] = np.asarray(out.gains.damping, dtype=np.float64)
    if out.decide_by is not None:
        reply["decide_by"] = float(out.decide_by)
    if infer_ms is not None:
        reply["server_timing"] = {"infer_ms": float(infer_ms)}
    return reply


def reply_to_output(reply: dict) -> PolicyOutput:
    """The inverse of :func:`output_to_reply` (client side)."""
    reply = keys_to_str(reply)
    if "actions" not in reply:
        raise DataError(f"server reply has no 'actions' (keys: {sorted(reply)})")
    gains = None
    if "stiffness" in reply:
        gains = Gains(stiffness=np.asarray(reply["stiffness"]).tolist(),
                      damping=np.asarray(reply["damping"]).tolist() if "damping" in reply else None)
    actions = np.asarray(reply["actions"], dtype=np.float64)
    ts = np.asarray(reply.get("timestamps", np.zeros(len(actions))), dtype=np.float64)
    decide = reply.get("decide_by")
    return PolicyOutput(actions, ts, str(reply.get("expert", "base")), np.asarray(reply.get("gate", np.zeros(0))),
                        np.asarray(reply.get("mask", np.zeros(0)), dtype=bool), gains,
                        decide_by=None if decide is None else float(decide))
