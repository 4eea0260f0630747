"""Find everything wrong with a replay buffer before anything trains on it.

Each problem is one line ``PATH: key=K, episode=E, frame=F: message`` (``-`` where a field does not
apply; the frame counts from the episode's start).  ``bridge data validate`` prints them and exits 2;
:func:`check` raises the first as a :class:`DataError`, which is how the sampler refuses bad data.
Repeated faults are reported once per episode and key (first frame, with a count).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import zarr

from bridge.data import schema
from bridge.data.replay_buffer import ReplayBuffer, open_group
from bridge.errors import DataError


@dataclass(frozen=True)
class Problem:
    path: str
    message: str
    key: str | None = None
    episode: int | None = None
    frame: int | None = None

    def __str__(self) -> str:
        def f(v):
            return "-" if v is None else str(v)

        return f"{self.path}: key={f(self.key)}, episode={f(self.episode)}, frame={f(self.frame)}: {self.message}"


def validate(source: str | os.PathLike | ReplayBuffer, max_problems: int = 1000) -> list[Problem]:
    """All problems found in a buffer (a path, or an opened :class:`ReplayBuffer`)."""
    if isinstance(source, ReplayBuffer):
        root, label = source.root, str(source.path)
    else:
        label = str(source)
        try:
            root = open_group(source)
        except DataError as e:
            return [Problem(label, str(e).removeprefix(f"{label}: "))]
    out: list[Problem] = []
    try:
        _check(root, label, out, max_problems)
    except _Enough:
        pass
    return out


def check(source: str | os.PathLike | ReplayBuffer) -> None:
    """Raise :class:`DataError` with the first problem (and how many more) if the buffer is invalid."""
    problems = validate(source, max_problems=50)
    if problems:
        more = ""
        if len(problems) > 1:
            more = f" (+{len(problems) - 1} more problems; run `bridge data validate {problems[0].path}`)"
        raise DataError(f"{problems[0]}{more}")


class _Enough(Exception):
    pass


def _check(root: zarr.Group, label: str, out: list[Problem], limit: int) -> None:
    def add(message, key=None, episode=None, frame=None):
        out.append(Problem(label, message, key, episode, frame))
        if len(out) >= limit:
            raise _Enough

    if "data" not in root or not isinstance(root["data"], zarr.Group):
        add("missing group 'data' (not a replay buffer)")
        return
    if "meta" not in root or "episode_ends" not in root["meta"]:
        add("missing array 'meta/episode_ends' (not a replay buffer)", key="meta/episode_ends")
        return
    ends = np.asarray(root["meta"]["episode_ends"][:])
    if ends.ndim != 1 or ends.dtype.kind not in "iu":
        add(f"expected a 1-D integer array, got shape {ends.shape} dtype {ends.dtype}", key="meta/episode_ends")
        return
    ends = ends.astype(np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    bad_ends = np.flatnonzero(ends - starts <= 0)
    for e in bad_ends:
        add(f"episode_ends not strictly increasing: ends[{e}]={ends[e]} after {starts[e]}", key="meta/episode_ends",
            episode=int(e))
    if len(bad_ends):
        return  # episode boundaries are meaningless; per-episode checks would only add noise
    if len(ends) == 0:
        add("buffer has no episodes", key="meta/episode_ends")
        return  # nothing per episode or per frame to check
    n = int(ends[-1])

    # metadata
    metas_raw = root.attrs.get(schema.EPISODES_ATTR, None)
    metas: list[schema.EpisodeMeta | None] = []
    if metas_raw is not None:
        if len(metas_raw) < len(ends):
            add(f"metadata for {len(metas_raw)} episodes but the buffer has {len(ends)}", key=schema.EPISODES_ATTR)
        for i, m in enumerate(list(metas_raw)[: len(ends)]):
            try:
                metas.append(schema.EpisodeMeta.from_dict(m))
            except (DataError, TypeError) as e:
                add(f"bad episode metadata: {e}", key=schema.EPISODES_ATTR, episode=i)
                metas.append(None)
    metas += [None] * (len(ends) - len(metas))

    data = root["data"]
    keys = sorted(data.array_keys())
    for k in schema.REQUIRED_KEYS:
        if k not in keys:
            add("required key missing", key=k)
    for i, m in enumerate(metas):
        if m is not None and m.source == "teleop" and schema.ACTION not in keys:
            add("desired actions missing: teleop episode without data/action", key=schema.ACTION, episode=i)

    arrays = {}
    for k in keys:
        arr = data[k]
        if arr.shape[0] < n:
            add(f"has {arr.shape[0]} frames but episode_ends[-1] = {n}", key=k)
            continue
        if arr.shape[0] > n:
            add(f"{arr.shape[0] - n} frames past episode_ends[-1] = {n} (an interrupted append? "
                f"opening the buffer for append truncates them)", key=k)
        spec = schema.spec_for(k)
        if spec is not None:
            problem = spec.check(arr)
            if problem:
                add(problem, key=k)
                continue
        if arr.ndim == 4 and arr.dtype == np.uint8:
            continue  # images: shape/dtype only (uint8 cannot be NaN)
        arrays[k] = np.asarray(arr[:n])

    def per_episode(key, bad_mask, message):
        """One problem per episode where ``bad_mask`` (frames,) is True: first frame + count."""
        idx = np.flatnonzero(bad_mask)
        if not len(idx):
            return
        eps = np.searchsorted(ends, idx, side="right")
        first = np.unique(eps, return_index=True)
        for e, j in zip(*first):
            count = int(np.sum(eps == e))
            add(f"{message}" + (f" ({count} frames)" if count > 1 else ""), key=key, episode=int(e),
                frame=int(idx[j] - starts[e]))

    teleop = np.zeros(n, dtype=bool)
    for i, m in enumerate(metas):
        if m is not None and m.source == "teleop":
            teleop[starts[i]:ends[i]] = True

    for k, a in arrays.items():
        if a.dtype.kind == "f":
            flat = a.reshape(n, -1)
            nonfinite = ~np.isfinite(flat)
            if k == schema.ACTION:
                allnan = np.isnan(flat).all(axis=1)
                per_episode(k, allnan & teleop, "desired actions missing (NaN) on a teleop episode")
                nonfinite &= ~allnan[:, None]  # all-NaN rows are the fill for episodes without actions
            per_episode(k, nonfinite.any(axis=1), "NaN or Inf")
    grip_sources = {schema.GRIPPER: 0, schema.ACTION: 6}
    for k, col in grip_sources.items():
        if k in arrays:
            g = arrays[k][:, col].astype(np.float64)
            bad = np.isfinite(g) & ((g < 0) | (g > schema.MAX_GRIPPER_WIDTH))
            if bad.any():
                per_episode(k, bad, f"implausible gripper width outside [0, {schema.MAX_GRIPPER_WIDTH}] m "
                                    f"(seen {np.nanmin(g):.3f}..{np.nanmax(g):.3f})")
    if schema.SUPPORT_LABEL in arrays:
        lab = arrays[schema.SUPPORT_LABEL]
        per_episode(schema.SUPPORT_LABEL, ~np.isin(lab, [0, 1, schema.SUPPORT_UNKNOWN]),
                    f"support_label must be 0, 1 or {schema.SUPPORT_UNKNOWN} (unknown)")
    if schema.TIMESTAMP in arrays:
        ts = arrays[schema.TIMESTAMP]
        step_bad = np.zeros(n, dtype=bool)
        if n > 1:
            step_bad[1:] = np.diff(ts) <= 0
            step_bad[starts[starts < n]] = False  # a new episode restarts the clock
        per_episode(schema.TIMESTAMP, step_bad, "timestamps not increasing")
