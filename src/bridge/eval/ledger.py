"""What a bench has finished, so an interrupted bench continues where it stopped.

The ledger is ``DIR/ledger.json``: one entry per finished unit of work (a dataset, a training, an
evaluation, an analysis) with its output path and duration.  A unit is written into a temporary
path and renamed into place *before* its entry is recorded, and the ledger itself is replaced
atomically, so after a crash at any instant every recorded entry points to a complete output, and
an unrecorded unit is simply redone (its partial temp output is discarded).  Two bench processes
may share a directory (e.g. an optional study beside the main run, on disjoint units): every
record re-reads the file under a lock and merges, so neither loses the other's entries.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from bridge.atomic_io import replace_path, write_json_atomic
from bridge.errors import BridgeError

LEDGER = "ledger.json"


class Ledger:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.path = self.root / LEDGER
        self.entries: dict[str, dict] = {}
        if self.path.exists():
            try:
                self.entries = json.loads(self.path.read_text())["entries"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise BridgeError(f"{self.path}: unreadable ledger ({e}); "
                                  "remove it to start the bench afresh") from None

    def done(self, key: str) -> bool:
        """True when ``key`` finished and its output still exists."""
        e = self.entries.get(key)
        if e is None:
            return False
        out = e.get("output")
        return out is None or (self.root / out).exists()

    def get(self, key: str) -> dict:
        return self.entries[key]

    def output(self, key: str) -> Path | None:
        out = self.entries[key].get("output")
        return None if out is None else self.root / out

    def record(self, key: str, output: str | os.PathLike | None = None, seconds: float = 0.0, **info) -> None:
        rel = None if output is None else os.path.relpath(Path(output), self.root)
        entry = {"output": rel, "seconds": round(float(seconds), 3),
                 "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **info}
        self.root.mkdir(parents=True, exist_ok=True)
        with _locked(self.root / f".{LEDGER}.lock"):  # another bench process may share this directory
            if self.path.exists():
                try:
                    self.entries = {**self.entries, **json.loads(self.path.read_text())["entries"]}
                except (json.JSONDecodeError, KeyError, TypeError):
                    pass  # ours is complete for what this process knows; rewrite it
            self.entries[key] = entry
            self._save()

    def forget(self, keys) -> None:
        """Drop ``keys``, so the bench redoes them."""
        with _locked(self.root / f".{LEDGER}.lock"):  # as record: keep what another process wrote
            if self.path.exists():
                self.entries = {**self.entries, **json.loads(self.path.read_text())["entries"]}
            for k in keys:
                self.entries.pop(k, None)
            self._save()

    def _save(self) -> None:
        write_json_atomic(self.path, {"entries": self.entries}, indent=1, sort_keys=True)


@contextmanager
def _locked(path: Path):
    """An exclusive advisory lock (POSIX flock) for a read-modify-write of the ledger."""
    import fcntl

    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@contextmanager
def staged_output(final: str | os.PathLike):
    """Yield a temporary sibling path; on success rename it to ``final`` (file or directory).

    Leftovers of an earlier crashed attempt are removed first, and nothing appears at ``final``
    unless the block finished.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.partial")
    _remove(tmp)
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    if not tmp.exists():
        raise BridgeError(f"{final}: the stage finished without writing its output")
    replace_path(tmp, final)


def remove_path(p: Path) -> None:
    """Remove a file, link or directory tree; nothing when absent."""
    _remove(Path(p))


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()
