"""Storage: dir/zip round trips, UMI layout properties, JpegXl reading, crash-safe appends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest
import zarr

from bridge.data import schema
from bridge.data.replay_buffer import ReplayBuffer, image_compressor
from bridge.data.schema import EpisodeMeta
from bridge.data.synthetic import make_buffer, make_episode
from bridge.errors import DataError


@pytest.mark.parametrize("name", ["demos.zarr", "demos.zarr.zip"])
def test_round_trip_dir_and_zip(tmp_path, name):
    path = tmp_path / name
    episodes = [make_episode(20 + 5 * i, source="teleop", role="support", image_size=16, seed=i,
                             stiffness=[1000] * 3 + [30] * 3)
                for i in range(3)]
    with ReplayBuffer.create(path) as rb:
        for data, meta in episodes:
            rb.add_episode(data, meta)
    rb = ReplayBuffer.open(path)
    assert rb.n_episodes == 3
    assert rb.episode_ends.tolist() == [20, 45, 75]
    for i, (data, meta) in enumerate(episodes):
        got = rb.get_episode(i)
        for k, v in data.items():
            np.testing.assert_array_equal(got[k], v.astype(got[k].dtype), err_msg=k)
            assert got[k].dtype == np.dtype(schema.spec_for(k).dtype)
        pose = np.concatenate([data["robot0_eef_pos"], data["robot0_eef_rot_axis_angle"]], -1)
        np.testing.assert_allclose(got["robot0_demo_start_pose"], np.repeat(pose[:1], len(pose), 0), atol=1e-6)
        np.testing.assert_allclose(got["robot0_demo_end_pose"][0], pose[-1], atol=1e-6)
        assert rb.episode_meta(i) == meta
    if name.endswith(".zip"):
        assert zipfile.is_zipfile(path)
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temp build dir left behind"


def test_umi_reader_requirements(tmp_path):
    """What UMI's ReplayBuffer asserts of a file: data/, meta/episode_ends (int64), all arrays T long."""
    path = make_buffer(tmp_path / "d.zarr.zip", n_episodes=2, lengths=[11, 13], image_size=8, source="teleop")
    with zarr.ZipStore(str(path), mode="r") as store:
        root = zarr.group(store=store)
        ends = root["meta"]["episode_ends"]
        assert ends.dtype == np.int64 and ends[:].tolist() == [11, 24]
        for key, arr in root["data"].items():
            assert arr.shape[0] == ends[-1], key
        assert root["data"]["camera0_rgb"].chunks[0] == 1  # images chunked per frame
        assert root["data"]["action"].shape == (24, 7)
        # UMI copies the store into memory: everything must decode through registered codecs
        mem = zarr.MemoryStore()
        zarr.copy_store(store, mem)
        assert zarr.group(mem)["data"]["robot0_eef_pos"][:].shape == (24, 3)


def test_reads_umi_style_jpegxl_zip_without_our_metadata(tmp_path):
    """A file built the way UMI builds one (no bridge attrs, JpegXl images) opens unchanged."""
    path = tmp_path / "umi.zarr.zip"
    rng = np.random.default_rng(0)
    T = 7
    img = (np.linspace(0, 255, 32 * 32 * 3).reshape(32, 32, 3) * np.ones((T, 1, 1, 1))).astype(np.uint8)
    with zarr.ZipStore(str(path), mode="w") as store:
        root = zarr.group(store=store)
        data, meta = root.require_group("data"), root.require_group("meta")
        meta.array("episode_ends", np.array([3, 7], dtype=np.int64), compressor=None)
        for k, d in [("robot0_eef_pos", 3), ("robot0_eef_rot_axis_angle", 3), ("robot0_gripper_width", 1),
                     ("robot0_demo_start_pose", 6), ("robot0_demo_end_pose", 6)]:
            data.array(k, rng.random((T, d)).astype(np.float32))
        data.array("camera0_rgb", img, chunks=(1, 32, 32, 3), compressor=image_compressor("jpegxl"))
    rb = ReplayBuffer.open(path)
    assert not rb.has_bridge_meta
    assert rb.n_episodes == 2 and rb.episode_lengths.tolist() == [3, 4]
    assert rb.array("camera0_rgb").compressor.codec_id == "imagecodecs_jpegxl"
    ep = rb.get_episode(1)
    assert np.abs(ep["camera0_rgb"].astype(int) - img[3:].astype(int)).max() <= 3
    meta = rb.episode_meta(0)
    assert meta.source == "handheld" and meta.role == "base"
    # appending to it keeps it UMI-readable and records metadata for all episodes
    rb = ReplayBuffer.open(path, mode="a")
    data2, meta2 = make_episode(5, seed=3)
    data2 = {k: v for k, v in data2.items() if k in rb.keys}
    data2["camera0_rgb"] = np.zeros((5, 32, 32, 3), np.uint8)
    rb.add_episode(data2, meta2)
    rb.close()
    rb = ReplayBuffer.open(path)
    assert rb.episode_ends.tolist() == [3, 7, 12]
    assert rb.episode_meta(2).start_time == meta2.start_time and rb.has_bridge_meta


def test_fill_values_for_mixed_sources(tmp_path):
    with ReplayBuffer.create(tmp_path / "m.zarr") as rb:
        d, m = make_episode(10, source="teleop", role="full_teleop")
        rb.add_episode(d, m)
        d, m = make_episode(8, source="handheld")
        d.pop("support_label")
        rb.add_episode(d, m)
        d, m = make_episode(6, source="handheld")
        with pytest.raises(DataError, match="key=robot0_gripper_width, episode=2"):
            rb.add_episode({k: v for k, v in d.items() if k != "robot0_gripper_width"}, m)
    rb = ReplayBuffer.open(tmp_path / "m.zarr")
    ep = rb.get_episode(1)
    assert np.isnan(ep["action"]).all()
    assert (ep["support_label"] == schema.SUPPORT_UNKNOWN).all()
    assert rb.n_episodes == 2


def test_metadata_with_numpy_values_is_stored_as_json(tmp_path):
    d, m = make_episode(5)
    m.extra = {"duration_s": np.float32(1.5), "n": np.int64(3), "arr": np.arange(3), "ok": np.bool_(True)}
    with ReplayBuffer.create(tmp_path / "a.zarr") as rb:
        rb.add_episode(d, m)
        m2 = make_episode(5)[1]
        m2.extra = {"bad": object()}
        with pytest.raises(DataError, match="cannot be stored as JSON"):
            rb.add_episode(d, m2)
    rb = ReplayBuffer.open(tmp_path / "a.zarr")
    assert rb.episode_meta(0).extra == {"duration_s": 1.5, "n": 3, "arr": [0, 1, 2], "ok": True}
    assert rb.n_episodes == 1 and rb.array("robot0_eef_pos").shape[0] == 5  # nothing written for the bad one


def test_bad_inputs_raise_one_line_errors(tmp_path):
    rb = ReplayBuffer.create(tmp_path / "b.zarr")
    d, m = make_episode(10, source="teleop", role="support")
    with pytest.raises(DataError, match="key=action, episode=0: required for source=teleop"):
        rb.add_episode({k: v for k, v in d.items() if k != "action"}, m)
    with pytest.raises(DataError, match="key=robot0_eef_pos, episode=0: expected shape"):
        rb.add_episode({**d, "robot0_eef_pos": np.zeros((10, 4))}, m)
    rb.add_episode(*make_episode(6, source="teleop", role="support", image_size=8))
    with pytest.raises(DataError, match=r"key=camera0_rgb, episode=1: frame shape \(16, 16, 3\) differs"):
        rb.add_episode(*make_episode(6, source="teleop", role="support", image_size=16))
    assert rb.array("robot0_eef_pos").shape[0] == 6  # refused before anything was written
    with pytest.raises(DataError, match="differ in length"):
        rb.add_episode({**d, "robot0_gripper_width": np.zeros((9, 1))}, m)
    with pytest.raises(DataError, match="source='robot'"):
        EpisodeMeta(source="robot")
    with pytest.raises(DataError, match="already exists"):
        ReplayBuffer.create(tmp_path / "b.zarr")
    with pytest.raises(DataError, match="no such file"):
        ReplayBuffer.open(tmp_path / "nope.zarr")
    (tmp_path / "junk.zarr.zip").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="junk.zarr.zip: not a readable zarr"):
        ReplayBuffer.open(tmp_path / "junk.zarr.zip")
    assert rb.n_episodes == 1


def test_zip_not_replaced_when_writing_fails(tmp_path):
    path = make_buffer(tmp_path / "z.zarr.zip", n_episodes=2, lengths=[5, 6])
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        with ReplayBuffer.open(path, mode="a") as rb:
            rb.add_episode(*make_episode(4, seed=9))
            raise RuntimeError("crash while recording")
    assert path.read_bytes() == before
    assert ReplayBuffer.open(path).n_episodes == 2


_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.data.synthetic import make_episode
    rb = ReplayBuffer.open(sys.argv[1], mode="a")
    data, meta = make_episode(400, image_size=64, seed=99)
    arr = rb.data["camera0_rgb"]
    # slow the frame writes down so the parent can kill us half-way through the images
    orig = type(arr).__setitem__
    def slow(self, sel, value):
        if self.shape[1:] == (64, 64, 3):
            for i in range(sel.start, sel.stop):
                orig(self, slice(i, i + 1), value[i - sel.start: i - sel.start + 1])
                if i == sel.start + 50:
                    print("HALFWAY", flush=True)
                if i > sel.start + 50:
                    time.sleep(0.01)  # the rest takes seconds: the kill always lands mid-episode
        else:
            orig(self, sel, value)
    type(arr).__setitem__ = slow
    rb.add_episode(data, meta)
    print("DONE", flush=True)
""")


def test_append_killed_half_way_leaves_earlier_episodes_readable(tmp_path):
    path = make_buffer(tmp_path / "k.zarr", n_episodes=3, lengths=[30, 40, 50], image_size=64)
    before = [ReplayBuffer.open(path).get_episode(i) for i in range(3)]
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "HALFWAY", line
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # the interrupted append grew the arrays but never committed episode_ends
    raw = zarr.open_group(str(path), mode="r")
    assert raw["data"]["camera0_rgb"].shape[0] > 120
    rb = ReplayBuffer.open(path)
    assert rb.n_episodes == 3 and rb.n_frames == 120
    for i in range(3):
        got = rb.get_episode(i)
        for k, v in before[i].items():
            np.testing.assert_array_equal(got[k], v, err_msg=k)
    # opening for append truncates the debris; the next append lands right after episode 2
    rb = ReplayBuffer.open(path, mode="a")
    assert rb.array("camera0_rgb").shape[0] == 120
    assert not list(path.rglob("*.partial"))
    rb.add_episode(*make_episode(10, image_size=64, seed=5))
    rb = ReplayBuffer.open(path)
    assert rb.episode_ends.tolist() == [30, 70, 120, 130]
    assert len(rb.root.attrs[schema.EPISODES_ATTR]) == 4
    appended = make_episode(10, image_size=64, seed=5)[0]["camera0_rgb"]
    np.testing.assert_array_equal(rb.get_episode(3)["camera0_rgb"], appended)
