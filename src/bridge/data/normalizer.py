"""Per-dimension affine normalisation: positions, gripper and force to [-1, 1], rot6d left as is.

Fitted on training data (min/max per feature dimension), saved as plain JSON next to a checkpoint.
A key fitted *per step* (``per_step_keys``; the action chunk under ``SamplerConfig.action_norm =
"per_step"``) gets one range per position of its window, shape (H, D): a chunk's first waypoints,
relative to the current pose, span a few millimetres while its last span decimetres, so one range
for all of them spends the network's [-1, 1] on the far waypoints and resolves the ones executed
next coarsely.
``y = x * scale + offset``; each range is floored (``MIN_RANGE``) so a nearly constant dimension
cannot amplify small live deviations, identity dimensions have scale 1 and offset 0.  Works on numpy
arrays and torch tensors.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from bridge.atomic_io import write_json_atomic
from bridge.errors import DataError

# Dimensions kept as they are (rot6d is already bounded in [-1, 1]).
IDENTITY_DIMS: dict[str, tuple[int, ...]] = {
    "action": tuple(range(3, 9)),  # pos3 | rot6d | grip
    "state": tuple(range(3, 15)),  # pos3 | rot6d (vs current) | rot6d (vs start) | grip [| force3]
    "scene": (),
}
RANGE_EPS = 1e-4  # without a floor (min_range 0): a dimension narrower than this maps to 0
# Floors on the fitted range, per key.  A dimension that barely varies in the training data (the
# fixture's tilt in the gripper frame: 0.0008 wide in the battery teleop set) would otherwise get a
# scale in the thousands, and the 0.4-degree tilt a rollout adds turned into inputs of +-20 to
# +-1000 that sent the policy off (docs/experiments.md).  Positions are in m, rot6d is unitless.
MIN_RANGE = {"scene": 0.05}
MIN_RANGE_DEFAULT = 0.01
# How the action's rot6d is treated (SamplerConfig.action_rot6d): "identity" as above, "range"
# scaled over its fitted range like the positions.
ACTION_ROT6D = ("identity", "range")
# How the action chunk's ranges are fitted (SamplerConfig.action_norm): "global", one range per
# dimension over every step of the chunk; "per_step", one per (step, dimension).
ACTION_NORM = ("global", "per_step")
FORMAT = "bridge-normalizer/1"


class Normalizer:
    def __init__(self, params: Mapping[str, Mapping[str, np.ndarray]]):
        """``params[key]`` holds ``scale``, ``offset`` (and, for the record, ``min``, ``max``)."""
        self.params = {k: {n: np.asarray(v, dtype=np.float32) for n, v in p.items()} for k, p in params.items()}
        self._torch_cache: dict = {}

    @property
    def keys(self) -> list[str]:
        return sorted(self.params)

    def __contains__(self, key: str) -> bool:
        return key in self.params

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(cls, source, identity_dims: Mapping[str, Iterable[int]] | None = None,
            min_range: Mapping[str, float] | None = None, per_step_keys: Iterable[str] = ()) -> Normalizer:
        """From a ``SequenceDataset`` (its raw features over every sample) or ``{key: (N, D) array}``
        (or an iterable of such dicts, reduced batch by batch).  Keys in ``per_step_keys`` must come
        as (N, H, D) and get (H, D) statistics."""
        per_step = set(per_step_keys)
        identity_dims = {**IDENTITY_DIMS, **(identity_dims or {})}
        if hasattr(source, "iter_raw_features"):
            batches = source.iter_raw_features()
        elif isinstance(source, Mapping):
            batches = [source]
        else:
            batches = source
        lo: dict[str, np.ndarray] = {}
        hi: dict[str, np.ndarray] = {}
        for batch in batches:
            for k, x in batch.items():
                x = np.asarray(x, dtype=np.float64)
                if k in per_step:
                    if x.ndim != 3:
                        raise DataError(f"Normalizer.fit: key={k}: per-step statistics need (N, H, D) features, "
                                        f"got shape {x.shape}")
                else:
                    x = x.reshape(-1, x.shape[-1])
                if not len(x):
                    continue
                if not np.isfinite(x).all():
                    raise DataError(f"Normalizer.fit: key={k}: non-finite values in the training features")
                mn, mx = x.min(axis=0), x.max(axis=0)
                if k in lo and lo[k].shape != mn.shape:
                    raise DataError(f"Normalizer.fit: key={k}: features of shape {mn.shape} after {lo[k].shape}")
                lo[k] = mn if k not in lo else np.minimum(lo[k], mn)
                hi[k] = mx if k not in hi else np.maximum(hi[k], mx)
        if not lo:
            raise DataError("Normalizer.fit: no data to fit on")
        params = {}
        floors = {**MIN_RANGE, **(min_range or {})}
        for k in lo:
            params[k] = _range_params(lo[k], hi[k], identity_dims.get(k, ()), floors.get(k, MIN_RANGE_DEFAULT))
        return cls(params)

    @classmethod
    def identity(cls, dims: Mapping[str, int]) -> Normalizer:
        return cls({k: {"scale": np.ones(d), "offset": np.zeros(d)} for k, d in dims.items()})

    # ----------------------------------------------------------------- applying
    def _get(self, key: str, x):
        if key not in self.params:
            raise DataError(f"Normalizer: no statistics for key={key} (has {', '.join(self.keys)})")
        p = self.params[key]
        if _is_torch(x):
            ck = (key, x.device, x.dtype)
            if ck not in self._torch_cache:
                import torch

                self._torch_cache[ck] = (torch.as_tensor(p["scale"], device=x.device, dtype=x.dtype),
                                         torch.as_tensor(p["offset"], device=x.device, dtype=x.dtype))
            return self._torch_cache[ck]
        return p["scale"], p["offset"]

    def normalize(self, key: str, x):
        scale, offset = self._get(key, x)
        _check_dim(key, x, scale)
        return x * scale + offset

    def unnormalize(self, key: str, x):
        scale, offset = self._get(key, x)
        _check_dim(key, x, scale)
        return (x - offset) / scale

    # ----------------------------------------------------------------- persistence
    def to_dict(self) -> dict:
        return {"format": FORMAT, "keys": {k: {n: v.tolist() for n, v in p.items()} for k, p in self.params.items()}}

    @classmethod
    def from_dict(cls, d: Mapping) -> Normalizer:
        if d.get("format") != FORMAT or "keys" not in d:
            raise DataError(f"not a normalizer file (format={d.get('format')!r}, expected {FORMAT!r})")
        for k, p in d["keys"].items():
            if "scale" not in p or "offset" not in p or np.shape(p["scale"]) != np.shape(p["offset"]):
                raise DataError(f"normalizer: key={k}: needs 'scale' and 'offset' of equal shape")
        return cls(d["keys"])

    def save(self, path: str | os.PathLike) -> Path:
        """Write JSON atomically."""
        return write_json_atomic(path, self.to_dict(), indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Normalizer:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise DataError(f"{path}: no such normalizer file") from None
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: not valid JSON ({e})") from None
        try:
            return cls.from_dict(d)
        except DataError as e:
            raise DataError(f"{path}: {e}") from None

    def __eq__(self, other) -> bool:
        return isinstance(other, Normalizer) and self.keys == other.keys and all(
            np.array_equal(self.params[k][n], other.params[k][n]) for k in self.keys for n in ("scale", "offset"))

    def per_step(self, key: str) -> bool:
        """Whether ``key`` has one range per window step ((H, D) statistics)."""
        return self.params[key]["scale"].ndim == 2

    def __repr__(self) -> str:
        return "Normalizer(" + ", ".join(f"{k}{list(p['scale'].shape)}" for k, p in self.params.items()) + ")"


def _range_params(lo: np.ndarray, hi: np.ndarray, identity: Iterable[int],
                  min_range: float = 0.0) -> dict[str, np.ndarray]:
    rng = hi - lo
    if min_range > 0:  # the range is at least min_range, centred on the data
        scale = 2.0 / np.maximum(rng, min_range)
        offset = -(hi + lo) / 2.0 * scale
    else:
        flat = rng < RANGE_EPS
        scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng))
        offset = np.where(flat, -(hi + lo) / 2.0, -1.0 - lo * scale)
    ident = [i for i in identity if i < len(lo)]
    scale[..., ident] = 1.0
    offset[..., ident] = 0.0
    return {"scale": scale, "offset": offset, "min": lo, "max": hi}


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _check_dim(key: str, x, scale) -> None:
    if x.shape[-1] != scale.shape[-1]:
        raise DataError(f"Normalizer: key={key}: last dimension {x.shape[-1]} != fitted {scale.shape[-1]}")
    if scale.ndim == 2 and (x.ndim < 2 or x.shape[-2] != scale.shape[0]):
        raise DataError(f"Normalizer: key={key}: per-step statistics for {scale.shape[0]} steps, "
                        f"got features of shape {tuple(x.shape)}")
