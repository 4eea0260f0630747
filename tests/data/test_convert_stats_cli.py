"""Converters (UMI <-> LeRobot v3 round trip), statistics as Table 1 defines them, CLI commands."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from bridge.cli import main
from bridge.data import convert, dataset_stats
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import EpisodeMeta
from bridge.data.synthetic import make_buffer, make_episode
from bridge.errors import DataError


@pytest.fixture(scope="module")
def teleop_buffer(tmp_path_factory):
    d = tmp_path_factory.mktemp("conv")
    return make_buffer(d / "src.zarr", n_episodes=3, lengths=[20, 15, 25], image_size=32, source="teleop",
                       role="support", with_force=True, scene_dim=4)


def _assert_same(a: ReplayBuffer, b: ReplayBuffer):
    assert a.keys == b.keys and a.episode_ends.tolist() == b.episode_ends.tolist()
    for i in range(a.n_episodes):
        ea, eb = a.get_episode(i), b.get_episode(i)
        for k in ea:
            assert ea[k].dtype == eb[k].dtype, k
            if k == "camera0_rgb":
                diff = np.abs(ea[k].astype(int) - eb[k].astype(int))
                assert diff.mean() < 4.0 and np.percentile(diff, 99) < 25, (diff.mean(), np.percentile(diff, 99))
            else:
                np.testing.assert_array_equal(ea[k], eb[k], err_msg=k)
        assert a.episode_meta(i) == b.episode_meta(i)


def test_lerobot_v3_layout(teleop_buffer, tmp_path):
    out = convert.umi_to_lerobot(teleop_buffer, tmp_path / "lr")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30.0
    assert info["total_episodes"] == 3 and info["total_frames"] == 60
    f = info["features"]
    assert f["observation.state"]["shape"] == [7] and f["action"]["shape"] == [7]
    cam = f["observation.images.camera0"]
    assert cam["dtype"] == "video" and cam["shape"] == [32, 32, 3]
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pandas()
    assert len(data) == 60 and {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(data.columns)
    np.testing.assert_allclose(data["timestamp"].values[20:23], [0, 1 / 30, 2 / 30], atol=1e-6)
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pandas()
    assert eps["dataset_from_index"].tolist() == [0, 20, 35] and eps["dataset_to_index"].tolist() == [20, 35, 60]
    assert eps["videos/observation.images.camera0/from_timestamp"].tolist() == pytest.approx([0, 20 / 30, 35 / 30])
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pandas()
    assert tasks.index.tolist() == ["synthetic"] and tasks["task_index"].tolist() == [0]
    st = json.loads((out / "meta" / "stats.json").read_text())
    assert len(st["observation.state"]["min"]) == 7
    assert np.array(st["observation.images.camera0"]["mean"]).shape == (3, 1, 1)
    assert (out / "videos" / "observation.images.camera0" / "chunk-000" / "file-000.mp4").stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder renamed away


@pytest.mark.parametrize("back_name", ["back.zarr", "back.zarr.zip"])
def test_round_trip_keeps_every_array(teleop_buffer, tmp_path, back_name):
    lr = convert.umi_to_lerobot(teleop_buffer, tmp_path / "lr")
    back = convert.lerobot_to_umi(lr, tmp_path / back_name)
    _assert_same(ReplayBuffer.open(teleop_buffer), ReplayBuffer.open(back))


def test_round_trip_mixed_handheld_and_teleop(tmp_path):
    src = tmp_path / "mix.zarr"
    with ReplayBuffer.create(src) as rb:
        rb.add_episode(*make_episode(12, source="handheld", seed=1))
        rb.add_episode(*make_episode(10, source="teleop", role="full_teleop", seed=2))
    back = convert.lerobot_to_umi(convert.umi_to_lerobot(src, tmp_path / "lr"), tmp_path / "back.zarr")
    a, b = ReplayBuffer.open(src), ReplayBuffer.open(back)
    assert np.isnan(b.get_episode(0)["action"]).all()
    np.testing.assert_array_equal(a.get_episode(1)["action"], b.get_episode(1)["action"])


def test_convert_refuses_and_keeps_existing(teleop_buffer, tmp_path):
    (tmp_path / "lr").mkdir()
    (tmp_path / "lr" / "keep.txt").write_text("x")
    with pytest.raises(DataError, match="already exists"):
        convert.umi_to_lerobot(teleop_buffer, tmp_path / "lr")
    assert (tmp_path / "lr" / "keep.txt").exists()
    with pytest.raises(DataError, match="not a LeRobot dataset"):
        convert.lerobot_to_umi(tmp_path / "lr", tmp_path / "x.zarr")
    assert main(["data", "convert", str(teleop_buffer), str(tmp_path / "lr"), "--to", "lerobot", "--overwrite"]) == 0
    assert not (tmp_path / "lr" / "keep.txt").exists()
    assert main(["data", "convert", str(tmp_path / "lr"), str(tmp_path / "u.zarr.zip"), "--to", "umi"]) == 0
    assert ReplayBuffer.open(tmp_path / "u.zarr.zip").n_episodes == 3


@pytest.mark.parametrize("name", ["old.zarr", "old.zarr.zip"])
def test_failed_overwrite_keeps_the_existing_buffer(teleop_buffer, tmp_path, monkeypatch, name):
    lr = convert.umi_to_lerobot(teleop_buffer, tmp_path / "lr")
    old = make_buffer(tmp_path / name, n_episodes=1, lengths=[9])

    def fail(self, data, meta):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ReplayBuffer, "add_episode", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        convert.lerobot_to_umi(lr, old, overwrite=True)
    monkeypatch.undo()
    assert ReplayBuffer.open(old).n_episodes == 1
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left behind
    convert.lerobot_to_umi(lr, old, overwrite=True)
    assert ReplayBuffer.open(old).n_episodes == 3


def _line_episode(T, x0, x1, fps=10.0, role="base", source="handheld", task="t", label=None):
    pos = np.zeros((T, 3), np.float32)
    pos[:, 0] = np.linspace(x0, x1, T)
    d = {"robot0_eef_pos": pos, "robot0_eef_rot_axis_angle": np.zeros((T, 3), np.float32),
         "robot0_gripper_width": np.full((T, 1), 0.05, np.float32)}
    if label is not None:
        d["support_label"] = label
    if source == "teleop":
        d["action"] = np.concatenate([pos, d["robot0_eef_rot_axis_angle"], d["robot0_gripper_width"]], -1)
    return d, EpisodeMeta(source=source, role=role, task=task, fps=fps)


def test_table1_support_fractions_by_hand(tmp_path):
    """Base: 0 -> 1 m over 101 frames at 10 Hz. Support starts at x = 0.8 (base frame 80: 8 s, 0.8 m
    before it) and runs 0.8 -> 0.9 m over 61 frames (6.1 s): temporal = 6.1/14.1, distance = 0.1/0.9."""
    base = tmp_path / "base.zarr"
    sup = tmp_path / "support.zarr"
    with ReplayBuffer.create(base) as rb:
        for _ in range(2):
            rb.add_episode(*_line_episode(101, 0.0, 1.0))
    with ReplayBuffer.create(sup) as rb:
        rb.add_episode(*_line_episode(61, 0.8, 0.9, role="support", source="teleop"))
        lab = (np.arange(50) >= 30).astype(np.uint8)
        rb.add_episode(*_line_episode(50, 0.0, 1.0, role="full_teleop", source="teleop", label=lab))
    s = dataset_stats.compute_stats([base, sup])["tasks"]["t"]
    assert s["demos_per_role"] == {"base": 2, "full_teleop": 1, "support": 1}
    assert s["support_temporal_pct_median"] == pytest.approx(100 * 6.1 / 14.1, rel=1e-6)
    assert s["support_distance_pct_median"] == pytest.approx(100 * 0.1 / 0.9, rel=1e-4)
    assert s["duration_s"]["base"]["mean"] == pytest.approx(10.1)
    assert s["duration_s"]["base"]["std"] == pytest.approx(0.0, abs=1e-9)
    assert s["path_length_m"]["support"]["mean"] == pytest.approx(0.1, rel=1e-4)
    assert s["support_phase_time_pct_median"]["full_teleop"] == pytest.approx(40.0)
    assert s["support_phase_path_pct_median"]["full_teleop"] == pytest.approx(100 * 20 / 49, rel=1e-4)
    text = dataset_stats.format_stats(dataset_stats.compute_stats([base, sup]))
    assert "43.3%" in text and "11.1%" in text and "10.1 +- 0.0" in text


def test_cli_info_and_stats(tmp_path, capsys):
    path = make_buffer(tmp_path / "d.zarr.zip", n_episodes=2, lengths=[30, 40], image_size=16, source="teleop",
                       role="support")
    assert main(["data", "info", str(path), "--episodes"]) == 0
    out = capsys.readouterr().out
    assert "2 episodes, 70 frames" in out and "camera0_rgb" in out and "(70, 16, 16, 3)" in out
    assert "source=teleop role=support task=synthetic" in out
    assert main(["data", "stats", str(path), "--json", str(tmp_path / "s.json")]) == 0
    assert "Demonstrations (Table 1)" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["tasks"]["synthetic"]["demos_per_role"] == {"support": 2}
    assert main(["data", "info", str(tmp_path / "missing.zarr")]) == 2
    assert "missing.zarr: no such file" in capsys.readouterr().err


def test_recompress_jpegxl_to_blosc(tmp_path):
    src = make_buffer(tmp_path / "j.zarr.zip", n_episodes=2, lengths=[6, 7], image_size=16, image_codec="jpegxl")
    assert main(["data", "convert", str(src), str(tmp_path / "b.zarr"), "--to", "umi"]) == 0
    a, b = ReplayBuffer.open(src), ReplayBuffer.open(tmp_path / "b.zarr")
    assert a.array("camera0_rgb").compressor.codec_id == "imagecodecs_jpegxl"
    assert b.array("camera0_rgb").compressor.codec_id == "blosc"
    for i in range(2):
        for k, v in a.get_episode(i).items():
            np.testing.assert_array_equal(b.get_episode(i)[k], v, err_msg=k)
