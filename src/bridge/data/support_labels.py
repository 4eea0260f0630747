"""Support labels from the desired-observed gap: find the contact-sensitive part of a teleop episode
without an operator's clutch.

A teleop episode records the pose commanded to the impedance controller (``action``) and the pose
the arm reached (``robot0_eef_pos``).  The controller turns the gap into force, F = K (x_d - x), so

    f_t = || K_trans * (x_d,t - x_t) ||        (N; K_trans = the first three stiffness entries)

is what the arm pushes with: high while something resists the motion (contact), low in free space,
where only tracking lag and (in DART-perturbed sim demos) the command perturbation open a gap.
A frame is support when f_t rises above ``on_n`` and stays support until f_t falls below ``off_n``
(hysteresis, so a dip between the two does not split a contact); off-gaps shorter than ``merge_s``
are closed, segments shorter than ``min_s`` are dropped, and each segment is widened by
``pad_before_s`` / ``pad_after_s``.  All durations are read from the ``timestamp`` key.

Defaults (:data:`DEFAULTS`), measured with ``benchmarks/label_support_accuracy.py`` on the sim
teleop sets (battery and pipe insertion, full teleop with DART perturbation and eval without;
pulley routing; K = 1000 N/m; figures in docs/data.md):

* ``on_n = 10``: the weakest insertion push peaks at 14 N (pipe), the strongest free-space excursion
  at 12.7 N (DART-perturbed pipe; the recorded action leaves the perturbation out, so its ~3 mm
  appear as a ~3 N gap, up to 12 N with tracking lag).  Without DART, free space stays below 7 N.
  At 10 N every episode of the six sets gets exactly one segment, on its phase, once ``min_s``
  drops the excursions; at 8 N the minimum length no longer removes them all.
* ``off_n = 5``: above the DART sets' typical free-space level (~3 N), where an off threshold of
  3 N lets an excursion run on into a false segment; 5-10 N score within 0.04 F1 of each other.
* ``min_s = 1.0``: free-space excursions above 10 N last at most 0.8 s, the shortest push 1.8 s.
* ``merge_s = 0.5``: a push that relaxes for under half a second is one contact; this changes no
  label on the sim sets and keeps a chattering real contact in one segment.
* ``pad_before_s = 4, pad_after_s = 0``: the labeller finds the push, but the sim's phase starts when
  the object is near the hole: 4.1-5.0 s before the force rises in battery, 5.6-6.7 s in pipe
  (0.3-0.5 s in pulley), and it ends 0.6-1.4 s before the force falls.  4 s is just under the
  shortest battery lead, so the padding stays inside the phase there; it lifts insertion F1 from
  0.27-0.40 to 0.78-0.89 and costs pulley 0.12 F1.  Padding after only adds frames outside the phase.

The gap measures force in any direction, so it cannot tell a contact-sensitive push from a load
carried along the motion: in pulley routing the stretched ring pulls from the start of the phase,
and there the labels match the phase best without padding (``pad_before_s=0``).
"""

from __future__ import annotations

import numbers
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bridge.atomic_io import atomic_dir, atomic_path
from bridge.data.replay_buffer import ReplayBuffer, is_zip
from bridge.data.schema import (
    ACTION,
    END_POSE,
    POS,
    START_POSE,
    SUPPORT_LABEL,
    SUPPORT_UNKNOWN,
    TIMESTAMP,
    EpisodeMeta,
)
from bridge.errors import ConfigError, DataError

# Slack on time comparisons (timestamps are float; frames are ~33 ms apart).
_EPS_S = 1e-6


@dataclass(frozen=True)
class LabelParams:
    """Thresholds (N) and durations (s) of the gap labeller; see the module docstring for the defaults."""

    on_n: float = 10.0
    off_n: float = 5.0
    min_s: float = 1.0
    merge_s: float = 0.5
    pad_before_s: float = 4.0
    pad_after_s: float = 0.0

    def __post_init__(self):
        for name, v in asdict(self).items():
            if isinstance(v, bool) or not (isinstance(v, numbers.Real) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"support labeller: {name}={v!r} must be a finite number >= 0")
        if self.off_n > self.on_n:
            raise ConfigError(f"support labeller: off threshold {self.off_n} N is above the on threshold "
                              f"{self.on_n} N (hysteresis needs off <= on)")


DEFAULTS = LabelParams()


# ---------------------------------------------------------------------------------------------- numpy core
def gap_force(action: np.ndarray, pos: np.ndarray, stiffness) -> np.ndarray:
    """(T,) force estimate ||K_trans * (desired - observed position)|| in N.

    ``action`` (T, >=3): desired positions first; ``pos`` (T, 3) observed; ``stiffness``: 3 or 6
    values (N/m first), or one number for all three axes.
    """
    k = np.asarray(stiffness, dtype=np.float64).reshape(-1)
    k = np.repeat(k, 3) if k.size == 1 else k[:3]
    if k.size != 3:
        raise ConfigError(f"stiffness: expected 1, 3 or 6 values, got {np.asarray(stiffness).reshape(-1).tolist()}")
    gap = np.asarray(action, dtype=np.float64)[:, :3] - np.asarray(pos, dtype=np.float64)[:, :3]
    return np.linalg.norm(gap * k, axis=-1)


def hysteresis(force: np.ndarray, on: float, off: float) -> np.ndarray:
    """Bool mask: on from the first frame with f > ``on`` until the first frame with f < ``off``."""
    force = np.asarray(force, dtype=np.float64)
    event = np.where(force > on, 1, np.where(force < off, -1, 0))
    idx = np.where(event != 0, np.arange(len(force)), -1)
    last = np.maximum.accumulate(idx) if len(idx) else idx
    return (last >= 0) & (event[np.maximum(last, 0)] == 1)


def segments(mask: np.ndarray) -> np.ndarray:
    """(n, 2) int array of half-open [start, stop) frame ranges where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return np.stack([np.flatnonzero(d == 1), np.flatnonzero(d == -1)], axis=1).astype(np.int64)


def _frame_ends(t: np.ndarray) -> np.ndarray:
    """When each frame's interval ends: the next frame's time, and one typical period after the last."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return np.append(t[1:], t[-1] + dt)


def _from_segments(segs, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    for a, b in segs:
        mask[a:b] = True
    return mask


def label_from_force(force: np.ndarray, timestamp: np.ndarray, params: LabelParams = DEFAULTS) -> np.ndarray:
    """Bool support mask from a force estimate: hysteresis, merge short gaps, drop short segments, pad.

    Gaps are merged before short segments are dropped, so a contact that flickers across the
    threshold counts with its full length.  Padding comes last; padded segments that meet join.
    """
    force = np.asarray(force, dtype=np.float64)
    t = np.asarray(timestamp, dtype=np.float64)
    if force.shape != t.shape or force.ndim != 1:
        raise DataError(f"force {force.shape} and timestamp {t.shape} must be 1-D and equally long")
    n = len(force)
    if n == 0:
        return np.zeros(0, dtype=bool)
    ends = _frame_ends(t)
    segs = [tuple(s) for s in segments(hysteresis(force, params.on_n, params.off_n))]
    merged: list[tuple[int, int]] = []
    for a, b in segs:
        if merged and t[a] - ends[merged[-1][1] - 1] < params.merge_s - _EPS_S:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    kept = [(a, b) for a, b in merged if ends[b - 1] - t[a] >= params.min_s - _EPS_S]
    padded = [(int(np.searchsorted(t, t[a] - params.pad_before_s - _EPS_S, side="left")),
               int(np.searchsorted(t, t[b - 1] + params.pad_after_s + _EPS_S, side="right")))
              for a, b in kept]
    return _from_segments(padded, n)


def score(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Per-frame precision / recall / F1 of ``pred`` against ``truth`` (0/1; SUPPORT_UNKNOWN frames skipped).

    With no positive predictions precision is 1 (nothing wrongly labelled); with no positive truth
    recall is 1; F1 is their harmonic mean (0 when both are 0).
    """
    pred = np.asarray(pred, dtype=bool)
    truth = np.asarray(truth)
    known = truth != SUPPORT_UNKNOWN
    p, g = pred[known], truth[known] == 1
    tp, fp, fn = int(np.sum(p & g)), int(np.sum(p & ~g)), int(np.sum(~p & g))
    return _metrics(tp, fp, fn, int(known.sum()))


def _metrics(tp: int, fp: int, fn: int, n_scored: int) -> dict:
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "tp": tp, "fp": fp, "fn": fn, "frames_scored": n_scored}


def sum_scores(scores) -> dict:
    """Pool per-episode :func:`score` results into one (frames counted, not episodes averaged)."""
    scores = list(scores)
    return _metrics(*(sum(s[k] for s in scores) for k in ("tp", "fp", "fn", "frames_scored")))


def has_ground_truth(labels: np.ndarray | None) -> bool:
    """True if ``support_label`` holds at least one known (0/1) frame."""
    return labels is not None and bool(np.any(np.asarray(labels) != SUPPORT_UNKNOWN))


# ---------------------------------------------------------------------------------------------- episodes
def episode_force(episode: dict, meta: EpisodeMeta, stiffness=None, where: str = "episode") -> np.ndarray:
    """The gap force of one episode (arrays as ``ReplayBuffer.get_episode`` returns them).

    ``stiffness`` is the fallback for an episode whose metadata has none.  Raises :class:`DataError`
    naming ``where`` (``PATH: episode=E``) and the key or field at fault.
    """
    if ACTION not in episode or np.all(np.isnan(episode[ACTION])):
        raise DataError(f"{where}: key={ACTION}: no desired actions (source={meta.source}; a handheld demo "
                        f"records no commands, and the gap labeller needs the poses commanded to the controller)")
    action = np.asarray(episode[ACTION])
    if np.any(~np.isfinite(action[:, :3])):
        frame = int(np.flatnonzero(~np.all(np.isfinite(action[:, :3]), axis=1))[0])
        raise DataError(f"{where}: key={ACTION}, frame={frame}: desired position is NaN or Inf")
    if POS not in episode:
        raise DataError(f"{where}: key={POS}: missing")
    k = meta.stiffness if meta.stiffness is not None else stiffness
    if k is None:
        raise DataError(f"{where}: field=stiffness: not in the episode metadata; pass --stiffness N "
                        f"(the controller's translational stiffness, N/m)")
    return gap_force(action, episode[POS], k)


def episode_time(episode: dict, meta: EpisodeMeta, where: str = "episode") -> np.ndarray:
    """Seconds since the episode's start: the ``timestamp`` key, or frame / fps where it is absent."""
    n = len(episode[POS])
    if TIMESTAMP not in episode:
        return np.arange(n, dtype=np.float64) / meta.fps
    t = np.asarray(episode[TIMESTAMP], dtype=np.float64)
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if len(bad):
        raise DataError(f"{where}: key={TIMESTAMP}, frame={int(bad[0]) + 1}: timestamps not increasing")
    return t


def label_episode(episode: dict, meta: EpisodeMeta, params: LabelParams = DEFAULTS, stiffness=None,
                  where: str = "episode") -> np.ndarray:
    """Bool support mask of one episode."""
    force = episode_force(episode, meta, stiffness, where)
    return label_from_force(force, episode_time(episode, meta, where), params)


_LABEL_KEYS = (ACTION, POS, TIMESTAMP, SUPPORT_LABEL)


def label_buffer_masks(rb: ReplayBuffer, params: LabelParams = DEFAULTS, stiffness=None) -> list[dict]:
    """Per episode: ``mask`` (gap labels), ``segments``, ``truth`` (the file's support_label or None)
    and ``score`` (None without ground truth).  Reads the low-dim keys only; raises before any write."""
    keys = [k for k in _LABEL_KEYS if k in rb]
    out = []
    for i in range(rb.n_episodes):
        ep = rb.get_episode(i, keys)
        meta = rb.episode_meta(i)
        mask = label_episode(ep, meta, params, stiffness, where=f"{rb.path}: episode={i}")
        truth = ep.get(SUPPORT_LABEL)
        gt = has_ground_truth(truth)
        out.append({"mask": mask, "segments": segments(mask), "truth": truth if gt else None,
                    "score": score(mask, truth) if gt else None})
    return out


def extract_segments(episode: dict, meta: EpisodeMeta, mask: np.ndarray, source: str = "",
                     episode_index: int = 0) -> list[tuple[dict, EpisodeMeta]]:
    """Each labelled segment of an episode as its own support episode: frames sliced, desired actions
    kept, timestamps from 0, start/end poses of the segment, ``support_label`` 1, role ``support``."""
    out = []
    t = episode_time(episode, meta)
    ends = _frame_ends(t)
    for a, b in segments(mask):
        a, b = int(a), int(b)
        frames = {k: np.asarray(v[a:b]) for k, v in episode.items() if k not in (START_POSE, END_POSE)}
        frames[TIMESTAMP] = t[a:b] - t[a]
        frames[SUPPORT_LABEL] = np.ones(b - a, dtype=np.uint8)
        extra = {**meta.extra, "duration_s": float(ends[b - 1] - t[a]),
                 "segment_of": {"path": str(source), "episode": int(episode_index), "frames": [a, b]}}
        seg_meta = replace(meta, source="teleop", role="support", start_time=meta.start_time + float(t[a]),
                           extra=extra)
        out.append((frames, seg_meta))
    return out


# ---------------------------------------------------------------------------------------------- buffers
def _replacing_buffer(dst: Path):
    """A temp path beside ``dst`` (a folder, or a zip by its suffix) that replaces ``dst`` once complete."""
    return atomic_path(dst, suffix=".zip") if is_zip(dst) else atomic_dir(dst)


def label_buffer(src: str | os.PathLike, dst: str | os.PathLike, params: LabelParams = DEFAULTS, *,
                 stiffness=None, as_segments: bool = False, overwrite: bool = False, labels: str = "gap") -> dict:
    """Write DST: SRC with ``support_label`` replaced by the gap labels, or (``as_segments``) one
    support episode per labelled segment.  Returns a report with per-episode and pooled scores
    against SRC's ground truth (where it has one).  ``labels="recorded"``: the segments of the
    labels SRC already has (an operator's clutch, the sim's phase) instead of the gap's, so the two
    labellings of one set can be compared downstream.

    Every episode is labelled before anything is written; DST is built beside itself and renamed
    into place, so an error leaves DST as it was and SRC is only read.
    """
    src, dst = Path(src), Path(dst)
    if dst.exists() and not overwrite:
        raise DataError(f"{dst}: already exists (use --overwrite)")
    rb = ReplayBuffer.open(src)
    try:
        if labels not in ("gap", "recorded"):
            raise ConfigError(f"labels={labels!r}: choose 'gap' or 'recorded'")
        return _write_labelled(rb, src, dst, params, stiffness, as_segments, recorded=labels == "recorded")
    finally:
        rb.close()


def _recorded_masks(rb: ReplayBuffer) -> list[dict]:
    out = []
    for i in range(rb.n_episodes):
        truth = rb.get_episode(i, [SUPPORT_LABEL]).get(SUPPORT_LABEL) if SUPPORT_LABEL in rb else None
        if not has_ground_truth(truth):
            raise DataError(f"{rb.path}: episode={i}: key={SUPPORT_LABEL}: no recorded support labels to cut "
                            "segments by")
        mask = np.asarray(truth) == 1
        out.append({"mask": mask, "segments": segments(mask), "truth": truth, "score": None})
    return out


def _write_labelled(rb: ReplayBuffer, src: Path, dst: Path, params: LabelParams, stiffness, as_segments: bool,
                    recorded: bool = False) -> dict:
    s, d = src.resolve(), dst.resolve()
    if d == s or s in d.parents:
        raise DataError(f"{dst}: destination is the source or inside it (SRC is never modified; pick another DST)")
    if rb.n_episodes == 0:
        raise DataError(f"{src}: no episodes to label")
    labelled = _recorded_masks(rb) if recorded else label_buffer_masks(rb, params, stiffness)
    n_segments = sum(len(e["segments"]) for e in labelled)
    if as_segments and n_segments == 0:
        raise DataError(f"{src}: no support segments found (the gap force never stayed above --on "
                        f"{params.on_n:g} N for --min-s {params.min_s:g} s); nothing to write")
    compressors = {k: rb.array(k).compressor for k in rb.keys}
    provenance = {"method": "recorded support_label"} if recorded else {"method": "desired-observed gap",
                                                                       **asdict(params)}
    written = 0
    with _replacing_buffer(dst) as tmp:
        with ReplayBuffer.create(tmp, overwrite=True) as out:
            for i, lab in enumerate(labelled):
                ep, meta = rb.get_episode(i), rb.episode_meta(i)
                if as_segments:
                    for frames, seg_meta in extract_segments(ep, meta, lab["mask"], str(src), i):
                        seg_meta.extra["support_label_from"] = provenance
                        out.add_episode(frames, seg_meta, compressors=compressors)
                        written += 1
                else:
                    ep[SUPPORT_LABEL] = lab["mask"].astype(np.uint8)
                    extra = {**meta.extra, "support_label_from": provenance}
                    out.add_episode(ep, replace(meta, extra=extra), compressors=compressors)
                    written += 1
    scored = [e["score"] for e in labelled if e["score"] is not None]
    return {
        "src": str(src), "dst": str(dst), "mode": "segments" if as_segments else "labels",
        "params": asdict(params), "episodes": rb.n_episodes, "segments": n_segments, "episodes_written": written,
        "frames": rb.n_frames, "frames_labelled": int(sum(int(e["mask"].sum()) for e in labelled)),
        "score": sum_scores(scored) if scored else None,
        "per_episode": [{"episode": i, "segments": e["segments"].tolist(), "score": e["score"]}
                        for i, e in enumerate(labelled)],
    }
