"""Atomic file writes and the project's JSON encoding.

Every file the project writes goes through a temp file beside the target and an ``os.replace``, so
a crash or a kill never leaves a half-written checkpoint, buffer, log or report, and whatever was
on disk before stays intact until the new version is complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy arrays and scalars (and paths); anything else is an error."""
    try:
        import numpy as np
    except ImportError:  # pragma: no cover - numpy is a dependency
        np = None
    if np is not None:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp/mkdtemp create owner-only files; what we publish gets the permissions a plain open() gives.
_FILE_MODE = 0o666 & ~_umask()
_DIR_MODE = 0o777 & ~_umask()


def _temp_beside(path: Path, suffix: str = "") -> Path:
    """A fresh, closed temp file name in ``path``'s folder (same file system, so rename is atomic)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent)
    os.fchmod(fd, _FILE_MODE)
    os.close(fd)
    return Path(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temp path beside ``path``; when the block ends cleanly it replaces ``path``.

    ``suffix`` keeps an extension on the temp name for writers that look at it (``.png``, ``.npz``).
    On an exception the temp file goes and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_beside(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kw) -> Iterator[IO]:
    """``open`` for writing through a temp file; flushed and fsynced before the rename."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """JSON (numpy-aware, see :func:`json_default`) written atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, default=json_default))


def write_npz_atomic(path: str | os.PathLike, arrays: dict) -> Path:
    import numpy as np

    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return Path(path)


def save_figure_atomic(fig, path: str | os.PathLike, **savefig_kw) -> Path:
    """``fig.savefig`` through a temp file with the target's extension (matplotlib reads it)."""
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:
        fig.savefig(tmp, **savefig_kw)
    return path


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


def replace_path(tmp: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Put the finished file or folder ``tmp`` at ``dst``, replacing what is there.

    A folder cannot be renamed over a non-empty one, so an existing ``dst`` is first moved aside to
    ``.<name>.old`` and removed only after the new one is in place.
    """
    tmp, dst = Path(tmp), Path(dst)
    if dst.exists() or dst.is_symlink():
        old = dst.with_name(f".{dst.name}.old")
        _remove(old)
        os.replace(dst, old)
        os.replace(tmp, dst)
        _remove(old)
    else:
        os.replace(tmp, dst)
    return dst


@contextmanager
def atomic_dir(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield an empty temp folder beside ``path``; on a clean exit it replaces ``path`` whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp" + suffix, dir=path.parent))
    tmp.chmod(_DIR_MODE)
    try:
        yield tmp
        replace_path(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

