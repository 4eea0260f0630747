"""A zarr v2 replay buffer in UMI's ``dataset.zarr(.zip)`` layout.

Layout: ``data/<key>`` arrays with time on axis 0 (all episodes concatenated), ``meta/episode_ends``
(int64, cumulative frame counts), and our per-episode metadata as JSON in the root attribute
``bridge_episodes``.  UMI's own ReplayBuffer requires only ``data``, ``meta/episode_ends`` and every
data array being ``episode_ends[-1]`` long, so files we write open there unchanged, and UMI files
(JpegXl-compressed images in a zip store) open here.

Appending is crash-safe on a directory store: the new frames are written first (every store write
is a temp file + rename), the metadata next, and ``episode_ends`` last, so an interrupted append
leaves only frames past ``episode_ends[-1]``, which readers ignore and opening for append truncates.
A ``*.zip`` target is built in a temporary directory beside it and zipped to a temp file that is
renamed over the target on :meth:`ReplayBuffer.close` (also at exit if you forget).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from collections.abc import Iterable, Mapping
from pathlib import Path

import numcodecs
import numpy as np
import zarr

from bridge.atomic_io import atomic_path
from bridge.data import schema
from bridge.data.schema import EpisodeMeta
from bridge.errors import DataError

try:  # JpegXl and other image codecs used by real UMI datasets
    import imagecodecs.numcodecs as _imagecodecs_numcodecs

    _imagecodecs_numcodecs.register_codecs(verbose=False)
except Exception:  # pragma: no cover - imagecodecs missing: JpegXl files cannot be decoded
    _imagecodecs_numcodecs = None

# Sizes of the chunks we write.
LOWDIM_CHUNK_FRAMES = 4096
ENDS_CHUNK = 1024
# Default fps for files that carry no metadata of ours (UMI's GoPro streams ~59.94 Hz).
UMI_DEFAULT_FPS = 59.94


def lowdim_compressor() -> numcodecs.abc.Codec:
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)


def image_compressor(codec: str = "blosc") -> numcodecs.abc.Codec:
    """``blosc`` (lossless, fast to decode: what training reads best) or ``jpegxl`` (UMI's, small)."""
    if codec == "blosc":
        return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.NOSHUFFLE)
    if codec == "jpegxl":
        if _imagecodecs_numcodecs is None:  # pragma: no cover
            raise DataError("image codec jpegxl needs the 'imagecodecs' package")
        return _imagecodecs_numcodecs.Jpegxl(level=95, numthreads=1)
    raise DataError(f"unknown image codec {codec!r} (use 'blosc' or 'jpegxl')")


def is_zip(path: str | os.PathLike) -> bool:
    return str(path).endswith(".zip")


class ReplayBuffer:
    """Episodes of time-aligned arrays; use :meth:`create` or :meth:`open`, not the constructor."""

    def __init__(self, root: zarr.Group, path: Path, mode: str, zip_target: Path | None = None,
                 image_codec: str = "blosc"):
        self.root = root
        self.path = path
        self.mode = mode
        self.image_codec = image_codec
        self._zip_target = zip_target
        self._closed = False
        self._finalizer = None
        if zip_target is not None:
            # Build directory (root.store.path) is zipped over the target at close / exit.
            self._finalizer = weakref.finalize(self, _finish_zip, root.store.path, str(zip_target))
        self._refresh()

    # ------------------------------------------------------------------ constructors
    @classmethod
    def create(cls, path: str | os.PathLike, overwrite: bool = False, image_codec: str = "blosc") -> ReplayBuffer:
        """A new empty buffer at ``path`` (a directory, or ``*.zip`` written at :meth:`close`)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise DataError(f"{path}: already exists (pass overwrite=True to replace it)")
        image_compressor(image_codec)  # fail early on a bad codec name
        path.parent.mkdir(parents=True, exist_ok=True)
        if is_zip(path):
            root = zarr.open_group(zarr.DirectoryStore(str(_build_dir(path))), mode="w")
            _init_layout(root)
            return cls(root, path, "a", zip_target=path, image_codec=image_codec)
        if path.exists():
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        root = zarr.open_group(zarr.DirectoryStore(str(path)), mode="w")
        _init_layout(root)
        return cls(root, path, "a", image_codec=image_codec)

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r", image_codec: str = "blosc") -> ReplayBuffer:
        """Open a directory or zip buffer; ``mode='a'`` to append (a zip is rewritten at close).

        Checks the structure (``data``, ``meta/episode_ends`` monotonic, array lengths) and raises
        :class:`DataError` naming the file and key; the content checks live in ``bridge.data.validate``.
        """
        path = Path(path)
        if mode not in ("r", "a"):
            raise DataError(f"{path}: mode must be 'r' or 'a', got {mode!r}")
        if not path.exists():
            raise DataError(f"{path}: no such file or directory")
        zip_target = None
        try:
            if is_zip(path) or path.is_file():
                if mode == "r":
                    store = zarr.ZipStore(str(path), mode="r")
                else:
                    build = _build_dir(path)
                    with zarr.ZipStore(str(path), mode="r") as src:
                        zarr.copy_store(src, zarr.DirectoryStore(str(build)))
                    store = zarr.DirectoryStore(str(build))
                    zip_target = path
            else:
                store = zarr.DirectoryStore(str(path))
                if mode == "a":
                    _remove_partial_files(path)
            root = zarr.open_group(store, mode="r" if mode == "r" else "r+")
        except DataError:
            raise
        except Exception as e:  # zipfile.BadZipFile, zarr errors on a non-zarr path, ...
            raise DataError(f"{path}: not a readable zarr replay buffer ({type(e).__name__}: {e})") from e
        problem = structure_problem(root)
        if problem:
            raise DataError(f"{path}: {problem}")
        rb = cls(root, path, mode, zip_target=zip_target, image_codec=image_codec)
        if mode == "a":
            rb._truncate_to_ends()
        return rb

    # ------------------------------------------------------------------ properties
    def _refresh(self) -> None:
        self._ends = np.asarray(self.root["meta"]["episode_ends"][:], dtype=np.int64)
        metas = self.root.attrs.get(schema.EPISODES_ATTR, None)
        self._has_meta = metas is not None
        self._metas = list(metas or [])[: len(self._ends)]

    @property
    def data(self) -> zarr.Group:
        return self.root["data"]

    @property
    def keys(self) -> list[str]:
        return sorted(self.data.array_keys())

    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    @property
    def n_frames(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def episode_ends(self) -> np.ndarray:
        return self._ends.copy()

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self._ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self._ends])).astype(np.int64)

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def __len__(self) -> int:
        return self.n_episodes

    def __repr__(self) -> str:
        return f"ReplayBuffer({str(self.path)!r}, episodes={self.n_episodes}, frames={self.n_frames}, keys={self.keys})"

    def array(self, key: str) -> zarr.Array:
        """The lazily-read zarr array of ``key`` over all frames (may hold trailing junk past the end)."""
        if key not in self.data:
            raise DataError(f"{self.path}: key={key}: not in buffer (keys: {', '.join(self.keys)})")
        return self.data[key]

    def episode_slice(self, i: int) -> slice:
        if not -self.n_episodes <= i < self.n_episodes:
            raise DataError(f"{self.path}: episode={i}: out of range (buffer has {self.n_episodes} episodes)")
        i %= self.n_episodes
        start = 0 if i == 0 else int(self._ends[i - 1])
        return slice(start, int(self._ends[i]))

    def get_episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        sl = self.episode_slice(i)
        keys = self.keys if keys is None else list(keys)
        return {k: np.asarray(self.array(k)[sl]) for k in keys}

    def episode_meta(self, i: int) -> EpisodeMeta:
        self.episode_slice(i)  # range check
        i %= self.n_episodes
        if i < len(self._metas):
            return EpisodeMeta.from_dict(self._metas[i])
        return EpisodeMeta(source="handheld", role="base", fps=UMI_DEFAULT_FPS, extra={"meta": "default"})

    def episode_metas(self) -> list[EpisodeMeta]:
        return [self.episode_meta(i) for i in range(self.n_episodes)]

    @property
    def has_bridge_meta(self) -> bool:
        """True if the file carries our per-episode metadata (False for plain UMI files)."""
        return self._has_meta

    # ------------------------------------------------------------------ writing
    def add_episode(self, data: Mapping[str, np.ndarray], meta: EpisodeMeta | None = None,
                    compressors: Mapping[str, numcodecs.abc.Codec] | None = None) -> int:
        """Append one episode (arrays with time on axis 0); returns its index.

        ``robot0_demo_start_pose`` / ``end_pose`` are derived from the observed poses when absent.
        Every episode must carry the buffer's keys, except ``action`` and ``support_label``, which
        are filled with NaN / 255 (unknown) where an episode lacks them.
        """
        if self.mode != "a" or self._closed:
            raise DataError(f"{self.path}: buffer is not open for writing")
        meta = meta or EpisodeMeta()
        meta_dict = meta.to_dict()  # fails before anything is written if it cannot be stored
        episode = self._prepare(dict(data), meta)
        n_new = len(next(iter(episode.values())))
        old_len = self.n_frames
        new_len = old_len + n_new
        existing = set(self.keys)
        missing = existing - set(episode)
        for k in sorted(missing):
            if k not in schema.FILL_VALUES:
                raise DataError(f"{self.path}: key={k}, episode={self.n_episodes}: missing (earlier episodes have it)")
            arr = self.data[k]
            episode[k] = np.full((n_new,) + arr.shape[1:], schema.FILL_VALUES[k], dtype=arr.dtype)
        for k in sorted(set(episode) - existing):
            if old_len and k not in schema.FILL_VALUES:
                raise DataError(f"{self.path}: key={k}, episode={self.n_episodes}: new key that earlier episodes lack")
        for k, v in episode.items():
            if k in self.data and self.data[k].shape[1:] != v.shape[1:]:
                raise DataError(f"{self.path}: key={k}, episode={self.n_episodes}: frame shape {v.shape[1:]} differs "
                                f"from the buffer's {self.data[k].shape[1:]}")
        compressors = dict(compressors or {})

        # 1. frames (arrays grow first; readers stop at episode_ends[-1])
        for k, v in episode.items():
            if k not in self.data:
                self._create_array(k, v, old_len, compressors.get(k))
            arr = self.data[k]
            arr.resize((new_len,) + arr.shape[1:])
            arr[old_len:new_len] = v.astype(arr.dtype, copy=False)
        # 2. metadata (may run one ahead of episode_ends; readers cut it to n_episodes)
        metas = self._full_meta_list() + [meta_dict]
        self.root.attrs.update({schema.EPISODES_ATTR: metas, schema.VERSION_ATTR: schema.SCHEMA_VERSION})
        # 3. commit: extend episode_ends
        self._append_end(new_len)
        self._refresh()
        return self.n_episodes - 1

    def _full_meta_list(self) -> list[dict]:
        metas = list(self._metas)
        while len(metas) < self.n_episodes:  # a foreign file: record defaults for its episodes
            metas.append(self.episode_meta(len(metas)).to_dict())
        return metas

    def _prepare(self, data: dict, meta: EpisodeMeta) -> dict[str, np.ndarray]:
        ep = self.n_episodes
        ep_label = f"{self.path}: episode={ep}"

        def key_label(k: str) -> str:
            return f"{self.path}: key={k}, episode={ep}"

        if not data:
            raise DataError(f"{ep_label}: no arrays given")
        out: dict[str, np.ndarray] = {}
        for k, v in data.items():
            v = np.asarray(v)
            if v.ndim == 0:
                raise DataError(f"{key_label(k)}: needs a time axis, got a scalar")
            spec = schema.spec_for(k)
            if spec is not None:
                want = np.dtype(spec.dtype)
                if v.dtype != want:
                    if want.kind == "f" and v.dtype.kind in "fiub":
                        v = v.astype(want)
                    elif want.kind == "u" and v.dtype.kind in "iub" and (v.size == 0 or 0 <= v.min() <= v.max() <= 255):
                        v = v.astype(want)
                    else:
                        raise DataError(f"{key_label(k)}: dtype {v.dtype} cannot be stored as {want}")
                problem = spec.check(v)
                if problem:
                    raise DataError(f"{key_label(k)}: {problem}")
            out[k] = v
        lengths = {k: len(v) for k, v in out.items()}
        if len(set(lengths.values())) != 1:
            raise DataError(f"{ep_label}: arrays differ in length: {lengths}")
        if next(iter(lengths.values())) == 0:
            raise DataError(f"{ep_label}: episode has no frames")
        if schema.POS in out and schema.ROT in out:
            pose = np.concatenate([out[schema.POS], out[schema.ROT]], axis=-1).astype(np.float32)
            out.setdefault(schema.START_POSE, np.repeat(pose[:1], len(pose), axis=0))
            out.setdefault(schema.END_POSE, np.repeat(pose[-1:], len(pose), axis=0))
        for k in schema.required_keys(meta):
            if k not in out:
                raise DataError(f"{key_label(k)}: required for source={meta.source} but missing")
        return out

    def _create_array(self, key: str, v: np.ndarray, old_len: int, compressor) -> None:
        is_image = v.ndim == 4 and v.dtype == np.uint8
        if compressor is None:
            compressor = image_compressor(self.image_codec) if is_image else lowdim_compressor()
        chunks = (1,) + v.shape[1:] if is_image else (LOWDIM_CHUNK_FRAMES,) + v.shape[1:]
        fill = schema.FILL_VALUES.get(key, 0)
        self.data.full(key, fill_value=fill, shape=(old_len,) + v.shape[1:], chunks=chunks, dtype=v.dtype,
                       compressor=compressor)

    def _append_end(self, new_end: int) -> None:
        """Extend ``meta/episode_ends`` by one value so that readers see all of it or none of it.

        The chunk holding the new value is written first (beyond the array's shape, so invisible),
        then the shape in ``.zarray``; each is one atomic file replace.
        """
        arr = self.root["meta"]["episode_ends"]
        n, c = arr.shape[0], arr.chunks[0]
        if arr.compressor is None and not arr.filters and arr.order == "C":
            ci = n // c
            buf = np.zeros(c, dtype=arr.dtype)
            if n > ci * c:
                buf[: n - ci * c] = arr[ci * c : n]
            buf[n - ci * c] = new_end
            arr.store[f"{arr.path}/{ci}"] = buf.tobytes()  # 1-D: the chunk key is its index
            arr.resize(n + 1)
        else:  # a foreign layout: plain zarr append
            arr.append(np.asarray([new_end], dtype=arr.dtype))

    def _truncate_to_ends(self) -> None:
        """Drop frames (and metadata) left past the last committed episode by an interrupted append."""
        n = self.n_frames
        for k in self.keys:
            arr = self.data[k]
            if arr.shape[0] != n:
                arr.resize((n,) + arr.shape[1:])
        metas = self.root.attrs.get(schema.EPISODES_ATTR, None)
        if metas is not None and len(metas) > self.n_episodes:
            self.root.attrs[schema.EPISODES_ATTR] = list(metas)[: self.n_episodes]
        self._refresh()

    # ------------------------------------------------------------------ closing
    def flush(self) -> None:
        """For a zip target: write the zip now (temp file + rename); a no-op for directories."""
        if self._zip_target is not None and not self._closed:
            _write_zip(self.root.store.path, str(self._zip_target))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._finalizer is not None:
            self._finalizer()  # zips the build directory over the target and removes it
        elif isinstance(self.root.store, zarr.ZipStore):
            self.root.store.close()

    def __enter__(self) -> ReplayBuffer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self._finalizer is not None:
            # failed while writing: keep the old target, drop the build directory
            self._finalizer.detach()
            shutil.rmtree(self.root.store.path, ignore_errors=True)
            self._closed = True
            return
        self.close()


def content_digest(path: str | os.PathLike) -> str:
    """A fingerprint of a buffer's demonstrations: SHA-256 (first 16 hex digits) over its episode
    ends, each episode's source and role, and every low-dimensional array (fewer than 4 axes) up to
    the last episode end, by key, dtype and shape.  Image arrays are left out (they are rendered
    from the states the low-dim arrays hold, and hashing them would read the whole video).

    Two scripted-demo runs with the same seeds on the same build give the same digest, which is how
    a bench run seed by seed in several sessions shows that its seeds trained on one dataset."""
    import hashlib
    import json

    h = hashlib.sha256()
    with ReplayBuffer.open(path) as rb:
        n = rb.n_frames
        h.update(rb.episode_ends.astype("<i8").tobytes())
        h.update(json.dumps([[m.source, m.role] for m in rb.episode_metas()]).encode())
        for key in rb.keys:
            a = rb.array(key)
            h.update(f"{key}|{a.dtype.str}|{a.shape[1:]}".encode())
            if a.ndim < 4:
                h.update(np.ascontiguousarray(a[:n]).tobytes())
    return h.hexdigest()[:16]


def open_group(path: str | os.PathLike) -> zarr.Group:
    """The raw zarr root of a directory or zip buffer, read-only, without any checks."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    try:
        zipped = is_zip(path) or path.is_file()
        store = zarr.ZipStore(str(path), mode="r") if zipped else zarr.DirectoryStore(str(path))
        return zarr.open_group(store, mode="r")
    except Exception as e:
        raise DataError(f"{path}: not a readable zarr replay buffer ({type(e).__name__}: {e})") from e


def _init_layout(root: zarr.Group) -> None:
    root.require_group("data")
    meta = root.require_group("meta")
    meta.zeros("episode_ends", shape=(0,), chunks=(ENDS_CHUNK,), dtype=np.int64, compressor=None)
    root.attrs.update({schema.EPISODES_ATTR: [], schema.VERSION_ATTR: schema.SCHEMA_VERSION})


def _build_dir(zip_target: Path) -> Path:
    """A fresh directory beside a zip target in which the buffer is built until it is zipped."""
    return Path(tempfile.mkdtemp(prefix=f".{zip_target.name}.", suffix=".build", dir=zip_target.parent))


def _write_zip(build_dir: str, target: str) -> None:
    with atomic_path(target) as tmp:
        with zarr.ZipStore(str(tmp), mode="w") as dst:
            zarr.copy_store(zarr.DirectoryStore(build_dir), dst)


def _finish_zip(build_dir: str, target: str) -> None:
    try:
        _write_zip(build_dir, target)
    finally:
        shutil.rmtree(build_dir, ignore_errors=True)


def _remove_partial_files(path: Path) -> None:
    """Remove temp files that a killed zarr write leaves (``*.partial``)."""
    for p in path.rglob("*.partial"):
        try:
            p.unlink()
        except OSError:
            pass


def structure_problem(root: zarr.Group) -> str | None:
    """The first structural problem that makes a group unusable as a replay buffer, or None."""
    if "data" not in root or not isinstance(root["data"], zarr.Group):
        return "missing group 'data' (not a replay buffer)"
    if "meta" not in root or "episode_ends" not in root["meta"]:
        return "missing array 'meta/episode_ends' (not a replay buffer)"
    ends = np.asarray(root["meta"]["episode_ends"][:])
    if ends.ndim != 1 or ends.dtype.kind not in "iu":
        return f"key=meta/episode_ends: expected a 1-D integer array, got shape {ends.shape} dtype {ends.dtype}"
    if len(ends):
        steps = np.diff(np.concatenate([[0], ends]))
        bad = np.flatnonzero(steps <= 0)
        if len(bad):
            return (f"key=meta/episode_ends, episode={int(bad[0])}: not strictly increasing "
                    f"(ends[{int(bad[0])}]={int(ends[bad[0]])} after {0 if bad[0] == 0 else int(ends[bad[0] - 1])})")
    n = int(ends[-1]) if len(ends) else 0
    for k, arr in root["data"].arrays():
        if arr.shape[0] < n:
            return f"key={k}: has {arr.shape[0]} frames but episode_ends[-1] = {n}"
    return None
