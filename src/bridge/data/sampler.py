"""Training samples from replay buffers: state history, images, future relative actions, masks.

One sample is anchored at a frame ``t`` of an episode (every frame is an anchor, so even a support
segment shorter than the action horizon yields samples).  Frame indices, per key:

* state (and scene): ``t - (To-1-k)*state_step`` for k = 0..To-1, clamped to the episode start;
* images: ``t - (Ti-1-k)*image_step``, clamped the same way;
* actions: ``t + latency_steps + k*action_step`` for k = 0..H-1; past the episode end the last frame
  is repeated and ``action_is_pad`` is True (``state_is_pad`` marks the clamped history frames).

``target='observed'`` learns the future observed poses and gripper (handheld / base data);
``target='desired'`` learns the future commanded ``action`` rows (teleop / support data), made
relative to the *observed* current pose; ``'auto'`` picks per episode (desired where present).
Low-dim inputs are loaded and turned into pose matrices once, so a sample costs a handful of small
matrix products; images are decoded per sample from a zarr handle that each DataLoader worker
opens lazily for itself.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import Dataset

from bridge.data import features, poses, schema
from bridge.data.images import ImageMask, ImageTransform, JitterConfig
from bridge.data.normalizer import ACTION_NORM, ACTION_ROT6D, Normalizer
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.validate import check as validate_check
from bridge.errors import DataError

TARGETS = ("observed", "desired", "auto")


@dataclass(frozen=True)
class SamplerConfig:
    """Which windows to cut (the policy's :class:`~bridge.data.schema.WindowSpec`) and how to load them."""

    window: schema.WindowSpec = field(default_factory=schema.WindowSpec)
    extra_latency_steps: int = 0  # frames added to the window's latency when training (a delay augmentation)
    use_force: bool = False
    image_size: int | None = None
    use_images: bool | None = None  # None: when the buffers have camera0_rgb
    image_key: str = schema.RGB
    jitter: JitterConfig | None = field(default_factory=JitterConfig)
    mask_path: str | None = None  # gripper-body mask (.json polygons, .npy or .png)
    validate: bool = True  # run bridge.data.validate on every buffer first
    # How the action's rot6d dimensions are normalised: "identity" keeps them as they are (UMI's
    # convention, the default); "range" scales them to [-1, 1] over their fitted range like the
    # positions, so a small network resolves the few hundredths of rot6d a task's rotations span
    # (docs/experiments.md: the CPU battery experts' rotation error drove them off the path).
    action_rot6d: str = "identity"
    # How the action chunk's ranges are fitted: "global", one per dimension over the whole chunk (the
    # default); "per_step", one per chunk step and dimension, so the waypoints executed next, a few
    # millimetres from the current pose, fill [-1, 1] as the far ones do (docs/experiments.md).
    action_norm: str = "global"

    @classmethod
    def from_policy(cls, policy_cfg, **rest) -> SamplerConfig:
        """The window and inputs of a policy config (``bridge.policy.PolicyConfig``): the windows a
        checkpoint was trained on; ``rest`` sets the others."""
        c = policy_cfg
        return cls(window=c.window, use_force=rest.pop("use_force", c.use_force), use_images=c.mode == "rgb", **rest)

    @property
    def latency_frames(self) -> int:
        """Frames between a sample's anchor and its first action."""
        return int(round(self.window.latency_steps)) + int(self.extra_latency_steps)

    def __post_init__(self):
        if self.extra_latency_steps < 0:
            raise DataError(f"SamplerConfig.extra_latency_steps must be >= 0, got {self.extra_latency_steps}")
        if self.action_rot6d not in ACTION_ROT6D:
            raise DataError(f"SamplerConfig.action_rot6d: {self.action_rot6d!r} is not one of {ACTION_ROT6D}")
        if self.action_norm not in ACTION_NORM:
            raise DataError(f"SamplerConfig.action_norm: {self.action_norm!r} is not one of {ACTION_NORM}")


@dataclass
class _Source:
    """Everything loaded from the buffers, shared by a dataset and its splits."""

    paths: list[str]
    episode_buffer: np.ndarray  # (E,) which buffer
    episode_local: np.ndarray  # (E,) index inside that buffer
    starts: np.ndarray  # (E,) global frame start
    lengths: np.ndarray  # (E,)
    buffer_frame_start: np.ndarray  # (E,) frame start inside its buffer
    metas: list[schema.EpisodeMeta]
    mats: np.ndarray  # (N,4,4) observed pose matrices, all episodes concatenated
    gripper: np.ndarray  # (N,1)
    target_mats: np.ndarray  # (N,4,4) action target poses (observed or desired per episode)
    target_gripper: np.ndarray  # (N,)
    label: np.ndarray  # (N,) f32, -1 unknown
    force: np.ndarray | None
    scene: np.ndarray | None
    has_images: bool
    image_shape: tuple | None


def _as_list(x) -> list:
    if isinstance(x, (str, os.PathLike, ReplayBuffer)):
        return [x]
    return list(x)


def _load(paths_or_buffers, cfg: SamplerConfig, target: str) -> _Source:
    buffers: list[ReplayBuffer] = []
    for item in _as_list(paths_or_buffers):
        rb = item if isinstance(item, ReplayBuffer) else ReplayBuffer.open(item)
        if cfg.validate:
            validate_check(rb)
        buffers.append(rb)
    if not buffers:
        raise DataError("SequenceDataset: no datasets given")
    use_images = cfg.use_images
    have_images = [cfg.image_key in rb for rb in buffers]
    if use_images is None:
        use_images = all(have_images) and cfg.window.image_horizon > 0
    elif use_images and not all(have_images):
        missing = [str(rb.path) for rb, h in zip(buffers, have_images) if not h]
        raise DataError(f"{missing[0]}: key={cfg.image_key}: images requested but missing")
    image_shape = None
    if use_images:
        shapes = {tuple(rb.array(cfg.image_key).shape[1:]) for rb in buffers}
        if len(shapes) > 1 and cfg.image_size is None:
            raise DataError(f"SequenceDataset: image shapes differ across datasets {sorted(shapes)}; set image_size")
        image_shape = shapes.pop() if len(shapes) == 1 else None
    use_scene = all(schema.SCENE in rb for rb in buffers)
    if use_scene:
        dims = {rb.array(schema.SCENE).shape[1] for rb in buffers}
        if len(dims) > 1:
            raise DataError(f"SequenceDataset: scene_state dimensions differ across datasets: {sorted(dims)}")
    if cfg.use_force:
        for rb in buffers:
            if schema.FORCE not in rb:
                raise DataError(f"{rb.path}: key={schema.FORCE}: use_force=True but the dataset has no force "
                                "(a config with policy.use_force: false trains without it)")

    cols = {k: [] for k in ("pos", "rot", "grip", "tmats", "tgrip", "label", "force", "scene")}
    ep_buf, ep_local, lengths, buf_start, metas = [], [], [], [], []
    for b, rb in enumerate(buffers):
        n = rb.n_frames
        pos = np.asarray(rb.array(schema.POS)[:n], dtype=np.float64)
        rot = np.asarray(rb.array(schema.ROT)[:n], dtype=np.float64)
        grip = np.asarray(rb.array(schema.GRIPPER)[:n], dtype=np.float64)
        action = np.asarray(rb.array(schema.ACTION)[:n], dtype=np.float64) if schema.ACTION in rb else None
        label = (np.asarray(rb.array(schema.SUPPORT_LABEL)[:n]).astype(np.float32) if schema.SUPPORT_LABEL in rb
                 else np.full(n, -1.0, np.float32))
        label[label == schema.SUPPORT_UNKNOWN] = -1.0
        tpose = np.concatenate([pos, rot], axis=-1)
        tgrip = grip[:, 0].copy()
        for i in range(rb.n_episodes):
            sl = rb.episode_slice(i)
            has_desired = action is not None and np.isfinite(action[sl]).all()
            if target == "desired" and not has_desired:
                raise DataError(f"{rb.path}: key=action, episode={i}: "
                                "target='desired' but the episode has no desired actions")
            if target == "desired" or (target == "auto" and has_desired):
                tpose[sl] = action[sl, :6]
                tgrip[sl] = action[sl, 6]
            ep_buf.append(b)
            ep_local.append(i)
            lengths.append(sl.stop - sl.start)
            buf_start.append(sl.start)
            metas.append(rb.episode_meta(i))
        cols["pos"].append(pos)
        cols["rot"].append(rot)
        cols["grip"].append(grip)
        cols["tmats"].append(tpose)
        cols["tgrip"].append(tgrip)
        cols["label"].append(label)
        if cfg.use_force:
            cols["force"].append(np.asarray(rb.array(schema.FORCE)[:n], dtype=np.float64))
        if use_scene:
            cols["scene"].append(np.asarray(rb.array(schema.SCENE)[:n], dtype=np.float32))
    lengths = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    pose6 = np.concatenate([np.concatenate(cols["pos"]), np.concatenate(cols["rot"])], axis=-1)
    return _Source(
        paths=[str(rb.path) for rb in buffers],
        episode_buffer=np.asarray(ep_buf, dtype=np.int64),
        episode_local=np.asarray(ep_local, dtype=np.int64),
        starts=starts,
        lengths=lengths,
        buffer_frame_start=np.asarray(buf_start, dtype=np.int64),
        metas=metas,
        mats=poses.pose_to_mat(pose6),
        gripper=np.concatenate(cols["grip"]),
        target_mats=poses.pose_to_mat(np.concatenate(cols["tmats"])),
        target_gripper=np.concatenate(cols["tgrip"]),
        label=np.concatenate(cols["label"]),
        force=np.concatenate(cols["force"]) if cfg.use_force else None,
        scene=np.concatenate(cols["scene"]) if use_scene else None,
        has_images=use_images,
        image_shape=image_shape,
    )


class SequenceDataset(Dataset):
    """A torch Dataset of training samples (see module doc and docs/contracts.md for the keys).

    ``normalizer=None`` fits a :class:`Normalizer` on this dataset's samples; pass one (e.g. loaded
    from a checkpoint) to reuse it.  :meth:`split` shares the buffers and the normaliser.
    """

    def __init__(self, paths_or_buffers, cfg: SamplerConfig = SamplerConfig(), target: str = "observed",
                 episodes: Sequence[int] | None = None, normalizer: Normalizer | None = None, train: bool = True,
                 _source: _Source | None = None):
        if target not in TARGETS:
            raise DataError(f"SequenceDataset: target={target!r} is not one of {TARGETS}")
        self.cfg = cfg
        self.target = target
        self.train = train
        self.source = _source if _source is not None else _load(paths_or_buffers, cfg, target)
        n_eps = len(self.source.lengths)
        if episodes is None:
            self.episodes = np.arange(n_eps)
        else:
            self.episodes = np.asarray(sorted(set(int(e) for e in episodes)), dtype=np.int64)
        if len(self.episodes) and (self.episodes.min() < 0 or self.episodes.max() >= n_eps):
            raise DataError(f"SequenceDataset: episodes must be in [0, {n_eps}), got {list(episodes)}")
        self._build_index()
        mask = ImageMask.from_file(cfg.mask_path) if cfg.mask_path else None
        self.image_transform = ImageTransform(cfg.image_size, cfg.jitter, mask)
        self._image_handles: dict[int, object] = {}
        self._handles_pid: int | None = None
        identity = {"action": ()} if cfg.action_rot6d == "range" else None
        self.normalizer = normalizer if normalizer is not None else (
            Normalizer.fit(self, identity_dims=identity,
                           per_step_keys=("action",) if cfg.action_norm == "per_step" else ()) if len(self) else None)

    # ------------------------------------------------------------------ indexing
    def _build_index(self) -> None:
        """(anchor global frame, episode) for every frame of the selected episodes, vectorised."""
        s = self.source
        lengths = s.lengths[self.episodes]
        valid = np.maximum(lengths - self.cfg.latency_frames, 0)  # the first action must be a real frame
        self._anchor_episode = np.repeat(self.episodes, valid)
        offsets = np.arange(int(valid.sum())) - np.repeat(np.cumsum(valid) - valid, valid)
        self._anchor_t = offsets.astype(np.int64)
        w = self.cfg.window
        self._state_offsets = -np.arange(w.state_horizon - 1, -1, -1, dtype=np.int64) * w.state_step
        self._image_offsets = -np.arange(w.image_horizon - 1, -1, -1, dtype=np.int64) * w.image_step
        self._action_offsets = self.cfg.latency_frames + np.arange(w.action_horizon, dtype=np.int64) * w.action_step

    def __len__(self) -> int:
        return len(self._anchor_t)

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def has_images(self) -> bool:
        return self.source.has_images

    @property
    def has_scene(self) -> bool:
        return self.source.scene is not None

    @property
    def state_dim(self) -> int:
        return features.state_dim(self.cfg.use_force)

    @property
    def scene_dim(self) -> int:
        return 0 if self.source.scene is None else self.source.scene.shape[1]

    def episode_meta(self, e: int) -> schema.EpisodeMeta:
        return self.source.metas[e]

    def episode_samples(self, e: int) -> np.ndarray:
        """The indices of the samples anchored in episode ``e`` (one of ``self.episodes``), in frame order."""
        return np.flatnonzero(self._anchor_episode == e)

    def _indices(self, e, t):
        """Global frame indices for state, images, actions (+ pad masks) of anchors (e, t); broadcasts."""
        s = self.source
        start = s.starts[e][..., None]
        last = s.lengths[e][..., None] - 1
        t = np.asarray(t)[..., None]
        st = t + self._state_offsets
        it = t + self._image_offsets
        at = t + self._action_offsets
        return (start + np.maximum(st, 0), st < 0, start + np.maximum(it, 0),
                start + np.minimum(at, last), at > last)

    # ------------------------------------------------------------------ samples
    def raw_sample(self, idx: int) -> dict[str, np.ndarray]:
        """Unnormalised low-dim features of one sample (no images)."""
        return self._raw(idx)[0]

    def _state_and_action(self, e, t, sidx, aidx) -> dict[str, np.ndarray]:
        """State features and relative action targets of anchors (e, t) (scalars or arrays)."""
        s = self.source
        cur = s.starts[e] + t
        start_mats = s.mats[s.starts[e]]
        force = s.force[sidx] if s.force is not None else None
        return {
            "state": features.state_features_from_mats(s.mats[sidx], start_mats, s.gripper[sidx], force),
            "action": features.actions_to_relative_from_mats(s.mats[cur], s.target_mats[aidx], s.target_gripper[aidx]),
        }

    def _raw(self, idx: int) -> tuple[dict[str, np.ndarray], int, int]:
        e, t = int(self._anchor_episode[idx]), int(self._anchor_t[idx])
        return self._raw_at(e, t), e, t

    def _raw_at(self, e, t) -> dict[str, np.ndarray]:
        """Unnormalised low-dim features of anchors (e, t): scalars for one sample, arrays for a batch."""
        s = self.source
        sidx, spad, _, aidx, apad = self._indices(e, t)
        cur = s.starts[e] + t
        out = {
            **self._state_and_action(e, t, sidx, aidx),
            "privileged": features.privileged_from_mats(s.mats[cur], s.mats[s.starts[e]]),
            "state_is_pad": spad,
            "action_is_pad": apad,
            "support_label": s.label[aidx],
        }
        if s.scene is not None:
            out["scene"] = s.scene[sidx]
        return out

    def _tensors(self, raw: dict[str, np.ndarray], e, t) -> dict[str, torch.Tensor]:
        norm = self.normalizer
        out = {
            "state": torch.from_numpy(_n(norm, "state", raw["state"])),
            "action": torch.from_numpy(_n(norm, "action", raw["action"])),
            "action_is_pad": torch.from_numpy(np.ascontiguousarray(raw["action_is_pad"])),
            "state_is_pad": torch.from_numpy(np.ascontiguousarray(raw["state_is_pad"])),
            "support_label": torch.from_numpy(np.ascontiguousarray(raw["support_label"])),
            "privileged": torch.from_numpy(raw["privileged"]),
            "episode_index": torch.as_tensor(e, dtype=torch.int64),
            "frame_index": torch.as_tensor(t, dtype=torch.int64),
        }
        if "scene" in raw:
            out["scene"] = torch.from_numpy(_n(norm, "scene", raw["scene"]))
        return out

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        if not 0 <= idx < len(self):
            if -len(self) <= idx < 0:
                idx += len(self)
            else:
                raise IndexError(idx)
        raw, e, t = self._raw(idx)
        out = self._tensors(raw, e, t)
        if self.source.has_images:
            out["image"] = self._image(e, t)
        return out

    def get_batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """A whole batch, already collated: the values of stacking ``self[i]`` for each index, in
        one vectorised pass over the pose matrices (the trainer fetches its batches this way; sample
        by sample a batch-64 fetch took ~10 ms of a ~125 ms CPU train step, this way 0.6 ms,
        ``benchmarks/train_step_overheads.py``).  Images are still decoded per sample, in order."""
        n = len(self)
        idx = np.asarray(list(indices), dtype=np.int64).reshape(-1)
        if not len(idx):
            raise IndexError("get_batch: no indices (a batch holds at least one sample)")
        bad = (idx < -n) | (idx >= n)
        if bad.any():
            raise IndexError(int(idx[bad][0]))
        idx = np.where(idx < 0, idx + n, idx)
        e, t = self._anchor_episode[idx], self._anchor_t[idx]
        out = self._tensors(self._raw_at(e, t), e, t)
        if self.source.has_images:
            out["image"] = torch.stack([self._image(int(a), int(b)) for a, b in zip(e, t)])
        return out

    def _image(self, e: int, t: int) -> torch.Tensor:
        s = self.source
        b = int(s.episode_buffer[e])
        arr = self._handle(b)
        local = s.buffer_frame_start[e] + np.clip(t + self._image_offsets, 0, None)
        if len(local) == 1:
            frames = arr[int(local[0])][None]
        else:
            frames = arr.get_orthogonal_selection((local,))
        return self.image_transform(frames, train=self.train)

    def _handle(self, b: int):
        """The image array of buffer ``b``, opened once per process (DataLoader workers fork)."""
        pid = os.getpid()
        if self._handles_pid != pid:
            self._image_handles = {}
            self._handles_pid = pid
        if b not in self._image_handles:
            self._image_handles[b] = ReplayBuffer.open(self.source.paths[b]).array(self.cfg.image_key)
        return self._image_handles[b]

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_image_handles"] = {}
        state["_handles_pid"] = None
        return state

    # ------------------------------------------------------------------ whole-dataset views
    def iter_raw_features(self, episodes_per_batch: int = 16) -> Iterator[dict[str, np.ndarray]]:
        """Unnormalised state/action/scene of every sample, a few episodes at a time (for fitting)."""
        s = self.source
        for lo in range(0, len(self.episodes), episodes_per_batch):
            eps = set(self.episodes[lo: lo + episodes_per_batch].tolist())
            sel = np.isin(self._anchor_episode, list(eps))
            e, t = self._anchor_episode[sel], self._anchor_t[sel]
            if not len(e):
                continue
            sidx, _, _, aidx, _ = self._indices(e, t)
            batch = self._state_and_action(e, t, sidx, aidx)
            if s.scene is not None:
                batch["scene"] = s.scene[sidx]
            yield batch

    def subset(self, episodes: Sequence[int], train: bool | None = None) -> SequenceDataset:
        """The same data restricted to ``episodes`` (global indices), sharing buffers and normaliser."""
        ds = SequenceDataset.__new__(SequenceDataset)
        ds.__dict__.update(self.__getstate__())
        ds.episodes = np.asarray(sorted(set(int(x) for x in episodes)), dtype=np.int64)
        ds.train = self.train if train is None else train
        ds._build_index()
        return ds

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[SequenceDataset, SequenceDataset]:
        """(train, val) by episode; val gets round(val_fraction * episodes) (>= 1 when possible)."""
        if not 0.0 <= val_fraction < 1.0:
            raise DataError(f"split: val_fraction must be in [0, 1), got {val_fraction}")
        eps = self.episodes.copy()
        n_val = int(round(val_fraction * len(eps)))
        if val_fraction > 0 and n_val == 0 and len(eps) >= 2:
            n_val = 1
        perm = np.random.default_rng(seed).permutation(len(eps))
        val = eps[perm[:n_val]]
        train = eps[perm[n_val:]]
        return self.subset(train, train=self.train), self.subset(val, train=False)

    def __repr__(self) -> str:
        return (f"SequenceDataset({len(self.source.paths)} file(s), episodes={self.n_episodes}, samples={len(self)}, "
                f"target={self.target}, images={self.has_images}, train={self.train})")


def _n(norm: Normalizer | None, key: str, x: np.ndarray) -> np.ndarray:
    if norm is None or key not in norm:
        return np.ascontiguousarray(x, dtype=np.float32)
    return np.ascontiguousarray(norm.normalize(key, x), dtype=np.float32)

