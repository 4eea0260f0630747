import json
import os
import stat

import numpy as np
import pytest

from bridge.atomic_io import atomic_dir, atomic_open, json_default, write_json_atomic, write_npz_atomic


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "results.json"
    write_json_atomic(path, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(path) as f:
            f.write('{"a": ')
            raise RuntimeError("killed mid-write")
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_numpy_values_and_published_permissions(tmp_path):
    path = write_json_atomic(tmp_path / "x.json", {"v": np.arange(3), "s": np.float32(0.5)})
    assert json.loads(path.read_text()) == {"v": [0, 1, 2], "s": 0.5}
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # not mkstemp's owner-only 0600
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        json_default(object())
    npz = write_npz_atomic(tmp_path / "log.npz", {"t": np.ones(4)})
    np.testing.assert_array_equal(np.load(npz)["t"], np.ones(4))


def test_atomic_dir_replaces_a_folder_whole_or_not_at_all(tmp_path):
    dst = tmp_path / "ckpt"
    with atomic_dir(dst) as tmp:
        (tmp / "a.txt").write_text("1")
    with pytest.raises(ValueError):
        with atomic_dir(dst) as tmp:
            (tmp / "b.txt").write_text("2")
            raise ValueError("save failed")
    assert sorted(p.name for p in dst.iterdir()) == ["a.txt"]
    with atomic_dir(dst) as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(p.name for p in dst.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
