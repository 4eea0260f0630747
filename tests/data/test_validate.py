"""Validation finds each kind of fault on a deliberately broken file, one line each, exit code 2."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest
import zarr

from bridge.cli import main
from bridge.data import schema
from bridge.data.synthetic import make_buffer
from bridge.data.validate import check, validate
from bridge.errors import DataError

LINE = re.compile(r"^(?P<path>.+): key=(?P<key>\S+), episode=(?P<ep>\S+), frame=(?P<frame>\S+): (?P<msg>.+)$")


@pytest.fixture()
def clean(tmp_path):
    return make_buffer(tmp_path / "clean.zarr", n_episodes=3, lengths=[20, 25, 30], source="teleop", role="support")


def _break(path, fn):
    root = zarr.open_group(str(path), mode="r+")
    fn(root)
    return path


def _set(root, key, ep_start, frame, value, col=None):
    arr = root["data"][key]
    a = arr[:]
    if col is None:
        a[ep_start + frame] = value
    else:
        a[ep_start + frame, col] = value
    arr[:] = a


def test_clean_file_has_no_problems(clean, capsys):
    assert validate(clean) == []
    check(clean)
    assert main(["data", "validate", str(clean)]) == 0


# (name, corruption, expected key, episode, frame, message fragment)
FAULTS = [
    ("nan", lambda r: _set(r, "robot0_eef_pos", 20, 3, np.nan, 0), "robot0_eef_pos", "1", "3", "NaN or Inf"),
    ("inf", lambda r: _set(r, "robot0_gripper_width", 45, 29, np.inf), "robot0_gripper_width", "2", "29", "NaN or Inf"),
    ("gripper_negative", lambda r: _set(r, "robot0_gripper_width", 20, 0, -0.01), "robot0_gripper_width", "1", "0",
     "implausible gripper width"),
    ("gripper_wide", lambda r: _set(r, "robot0_gripper_width", 45, 7, 0.5), "robot0_gripper_width", "2", "7",
     "implausible gripper width"),
    ("action_gripper", lambda r: _set(r, "action", 0, 2, 0.3, 6), "action", "0", "2", "implausible gripper width"),
    ("desired_missing", lambda r: _set(r, "action", 20, 4, np.full(7, np.nan)), "action", "1", "4",
     "desired actions missing"),
    ("no_action_key", lambda r: r["data"].pop("action"), "action", "0", "-", "desired actions missing"),
    ("missing_key", lambda r: r["data"].pop("robot0_gripper_width"), "robot0_gripper_width", "-", "-",
     "required key missing"),
    ("wrong_shape", lambda r: r["data"].array("robot0_gripper_width", np.zeros((75, 2), np.float32), overwrite=True),
     "robot0_gripper_width", "-", "-", "expected shape (T,1)"),
    ("wrong_dtype", lambda r: r["data"].array("robot0_eef_pos", np.zeros((75, 3), np.int32), overwrite=True),
     "robot0_eef_pos", "-", "-", "expected dtype float32 or float64, got int32"),
    ("short_array", lambda r: r["data"]["robot0_eef_pos"].resize(70, 3), "robot0_eef_pos", "-", "-",
     "has 70 frames but episode_ends[-1] = 75"),
    ("trailing_frames", lambda r: r["data"]["timestamp"].resize(80), "timestamp", "-", "-",
     "5 frames past episode_ends"),
    ("non_monotonic",
     lambda r: r["meta"].array("episode_ends", np.array([20, 15, 75]), overwrite=True, compressor=None),
     "meta/episode_ends", "1", "-", "not strictly increasing"),
    ("bad_label", lambda r: _set(r, "support_label", 0, 1, 7), "support_label", "0", "1", "support_label must be"),
    ("timestamps", lambda r: _set(r, "timestamp", 45, 10, 0.0), "timestamp", "2", "10", "timestamps not increasing"),
    ("meta_count", lambda r: r.attrs.update({schema.EPISODES_ATTR: r.attrs[schema.EPISODES_ATTR][:1]}),
     schema.EPISODES_ATTR, "-", "-", "metadata for 1 episodes"),
    ("meta_bad",
     lambda r: r.attrs.update({schema.EPISODES_ATTR: [{"source": "robot"}] + r.attrs[schema.EPISODES_ATTR][1:]}),
     schema.EPISODES_ATTR, "0", "-", "bad episode metadata"),
    ("not_a_buffer", lambda r: r.pop("meta"), "meta/episode_ends", "-", "-", "missing array 'meta/episode_ends'"),
]


@pytest.mark.parametrize("name,corrupt,key,ep,frame,fragment", FAULTS, ids=[f[0] for f in FAULTS])
def test_each_fault_is_one_line_naming_key_episode_frame(clean, capsys, name, corrupt, key, ep, frame, fragment):
    _break(clean, corrupt)
    problems = validate(clean)
    assert problems, name
    lines = [str(p) for p in problems]
    matches = [LINE.match(line) for line in lines]
    assert all(matches), lines
    hit = [m for m in matches if m["key"] == key and m["ep"] == ep and m["frame"] == frame and fragment in m["msg"]]
    assert hit, f"{name}: expected key={key} episode={ep} frame={frame} '{fragment}' in {lines}"
    assert all(m["path"] == str(clean) for m in matches)
    # the CLI prints the same lines and exits 2; training refuses the file the same way
    assert main(["data", "validate", str(clean)]) == 2
    assert capsys.readouterr().out.strip().splitlines() == lines
    with pytest.raises(DataError, match=re.escape(lines[0])):
        check(clean)


def test_repeated_faults_reported_once_per_episode(clean):
    _break(clean, lambda r: r["data"]["robot0_eef_pos"].__setitem__(slice(20, 45), np.nan))
    problems = validate(clean)
    assert len(problems) == 1 and problems[0].episode == 1 and problems[0].frame == 0
    assert "(25 frames)" in problems[0].message


def test_handheld_rows_without_actions_are_not_faults(tmp_path):
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.data.synthetic import make_episode

    with ReplayBuffer.create(tmp_path / "mix.zarr") as rb:
        rb.add_episode(*make_episode(10, source="teleop", role="full_teleop"))
        rb.add_episode(*make_episode(12, source="handheld"))
    assert validate(tmp_path / "mix.zarr") == []


def test_console_command_exit_codes(clean, tmp_path):
    assert main(["data", "validate", str(clean)]) == 0
    missing = subprocess.run([sys.executable, "-m", "bridge.cli", "data", "validate", str(tmp_path / "nope.zarr")],
                             capture_output=True, text=True)
    assert missing.returncode == 2
    assert missing.stdout.strip() == f"{tmp_path / 'nope.zarr'}: key=-, episode=-, frame=-: no such file or directory"


def test_any_finite_rotation_vector_is_valid(clean):
    """|r| > pi names the same rotation as its wrapped form (a float32 pi-rotation is just past pi)."""
    root = zarr.open_group(str(clean), mode="a")
    _set(root, "robot0_eef_rot_axis_angle", 0, 5, [4.0, 0, 0])
    _set(root, "robot0_eef_rot_axis_angle", 0, 6, [np.float32(np.pi), 0, 0])
    assert validate(clean) == []
