"""Support labels from the desired-observed gap: the labeller on known contacts, and ``bridge data label-support``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from bridge.cli import main
from bridge.data import support_labels as sl
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import (
    ACTION,
    END_POSE,
    GRIPPER,
    POS,
    ROT,
    START_POSE,
    SUPPORT_LABEL,
    SUPPORT_UNKNOWN,
    TIMESTAMP,
    EpisodeMeta,
)
from bridge.data.validate import check
from bridge.errors import ConfigError, DataError

K = [1000.0, 1000.0, 1000.0, 30.0, 30.0, 30.0]
FPS = 30.0
# The labeller's steps one at a time: no padding, a short minimum length.
PLAIN = sl.LabelParams(on_n=10.0, off_n=5.0, min_s=0.3, merge_s=0.0, pad_before_s=0.0, pad_after_s=0.0)


def press_trajectory(T=300, contact=(100, 200), surface=0.10, rate=0.004, depth=0.02, seed=0):
    """Observed and desired positions of a hand moving down onto a surface.

    In free space the arm tracks the command up to ~1 mm of lag; in ``contact`` the observed
    position stops at ``surface`` while the desired one goes on down at ``rate`` m/frame, to
    ``depth`` below it, so the gap force K * gap (1000 N/m) rises by 4 N per frame to 20 N.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(T) / FPS
    obs = np.zeros((T, 3))
    obs[:, 0] = 0.4 + 0.001 * np.arange(T)
    obs[:, 2] = np.where(np.arange(T) < contact[0], surface + 0.001 * (contact[0] - np.arange(T)), surface)
    obs[contact[1]:, 2] = surface + 0.002 * np.arange(T - contact[1])
    desired = obs + rng.normal(0.0, 0.0003, (T, 3))
    a, b = contact
    desired[a:b, 2] = surface - np.minimum(depth, rate * np.arange(1, b - a + 1))
    return t, obs, desired


def force_of(obs, desired, k=1000.0):
    return sl.gap_force(np.c_[desired, np.zeros((len(desired), 4))], obs, k)


# ---------------------------------------------------------------------------------------------- labeller
def test_recovers_a_known_contact_interval():
    t, obs, desired = press_trajectory()
    f = force_of(obs, desired)
    assert f[:100].max() < 2.0 and f[130:200].min() > 19.0
    segs = sl.segments(sl.label_from_force(f, t, PLAIN))
    assert len(segs) == 1
    start, stop = segs[0]
    assert abs(start - 100) <= 2 and abs(stop - 200) <= 2  # crosses 10 N on the third contact frame


def test_short_spike_dropped_and_dip_kept_inside_one_segment():
    t, obs, desired = press_trajectory()
    desired[250:254, 2] = obs[250:254, 2] - 0.03      # 30 N for 4 frames (0.13 s): a bump in free space
    desired[140:150, 2] = obs[140:150, 2] - 0.007     # a 7 N dip (between off 5 and on 10) inside the contact
    f = force_of(obs, desired)
    segs = sl.segments(sl.label_from_force(f, t, PLAIN))
    assert len(segs) == 1 and abs(segs[0][0] - 100) <= 2 and abs(segs[0][1] - 200) <= 2
    # without hysteresis the dip splits the contact; with no minimum length the spike is a segment
    no_hyst = sl.segments(sl.label_from_force(f, t, replace(PLAIN, off_n=10.0)))
    assert [tuple(s) for s in no_hyst] == [(int(segs[0][0]), 140), (150, int(segs[0][1]))]
    no_min = sl.segments(sl.label_from_force(f, t, replace(PLAIN, min_s=0.0)))
    assert (250, 254) in [tuple(s) for s in no_min]


def test_merge_pad_and_durations_from_timestamps():
    t, obs, desired = press_trajectory()
    desired[140:146, 2] = obs[140:146, 2] - 0.001     # released to 1 N for 0.2 s
    f = force_of(obs, desired)
    assert len(sl.segments(sl.label_from_force(f, t, PLAIN))) == 2
    merged = sl.segments(sl.label_from_force(f, t, replace(PLAIN, merge_s=0.5)))
    assert len(merged) == 1
    a, b = merged[0]
    padded = sl.segments(sl.label_from_force(
        f, t, replace(PLAIN, merge_s=0.5, pad_before_s=1.0, pad_after_s=0.5)))
    assert [tuple(s) for s in padded] == [(a - 30, b + 15)]
    big_pad = sl.label_from_force(f, t, replace(PLAIN, pad_before_s=100, pad_after_s=100))
    assert big_pad.all()  # clipped to the episode
    # min_s is seconds on the timestamp clock: the same 12 frames last 1.2 s at 10 Hz, 0.4 s at 30 Hz
    force = np.zeros(40)
    force[10:22] = 20.0
    p = replace(PLAIN, min_s=1.0)
    assert sl.label_from_force(force, np.arange(40) / 10.0, p).sum() == 12
    assert sl.label_from_force(force, np.arange(40) / 30.0, p).sum() == 0


def test_hysteresis_segments_and_scores_by_hand():
    f = np.array([0, 11, 6, 6, 4, 6, 11, 12, 3, 11])
    np.testing.assert_array_equal(sl.hysteresis(f, 10, 5), [0, 1, 1, 1, 0, 0, 1, 1, 0, 1])
    np.testing.assert_array_equal(sl.segments(sl.hysteresis(f, 10, 5)), [[1, 4], [6, 8], [9, 10]])
    assert sl.segments(np.zeros(3, bool)).shape == (0, 2)
    pred = np.array([1, 1, 0, 0, 1, 0], bool)
    truth = np.array([1, 0, 1, SUPPORT_UNKNOWN, 1, 0], np.uint8)
    s = sl.score(pred, truth)  # the unknown frame is not scored
    assert (s["tp"], s["fp"], s["fn"], s["frames_scored"]) == (2, 1, 1, 5)
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)
    pooled = sl.sum_scores([s, sl.score(np.ones(2, bool), np.ones(2, np.uint8))])
    assert pooled["tp"] == 4 and pooled["precision"] == pytest.approx(0.8)


def test_gap_force_uses_per_axis_stiffness_and_rejects_bad_parameters():
    action = np.array([[0.01, 0.01, 0.01, 0, 0, 0, 0.05]])
    pos = np.zeros((1, 3))
    assert sl.gap_force(action, pos, [100, 200, 200, 30, 30, 30])[0] == pytest.approx(3.0)
    assert sl.gap_force(action, pos, 1000)[0] == pytest.approx(10 * np.sqrt(3))
    with pytest.raises(ConfigError, match="off threshold"):
        sl.LabelParams(on_n=5, off_n=6)
    with pytest.raises(ConfigError, match="min_s"):
        sl.LabelParams(min_s=-1)


# ---------------------------------------------------------------------------------------------- buffers and CLI
def contact_episode(T=120, contacts=((40, 80),), truth_lead=6, source="teleop", stiffness=K, seed=0,
                    image_size=None):
    """Frames + meta of a teleop episode with a 20 N press (desired 2 cm below observed) in each of
    ``contacts``; the ground-truth phase starts ``truth_lead`` frames before each press."""
    rng = np.random.default_rng(seed)
    u = np.linspace(0, 1, T)
    pos = np.c_[0.4 + 0.1 * u, 0.05 * np.sin(3 * u), 0.2 - 0.1 * u].astype(np.float32) + rng.normal(0, 1e-4, (T, 3))
    rot = np.tile([2.8, 0.02, 0.3], (T, 1))
    grip = np.full((T, 1), 0.04)
    desired = pos + rng.normal(0, 3e-4, (T, 3))
    truth = np.zeros(T, np.uint8)
    for a, b in contacts:
        desired[a:b, 2] -= 0.02
        truth[max(a - truth_lead, 0):b] = 1
    frames = {POS: pos, ROT: rot, GRIPPER: grip, TIMESTAMP: np.arange(T) / FPS, SUPPORT_LABEL: truth}
    if source == "teleop":
        frames[ACTION] = np.c_[desired, rot, grip]
    if image_size:
        frames["camera0_rgb"] = rng.integers(0, 255, (T, image_size, image_size, 3), dtype=np.uint8)
    meta = EpisodeMeta(source=source, role="full_teleop" if source == "teleop" else "base", task="press",
                       stiffness=stiffness if source == "teleop" else None, fps=FPS, extra={"seed": seed})
    return frames, meta


def write(path, episodes) -> Path:
    with ReplayBuffer.create(path) as rb:
        for frames, meta in episodes:
            rb.add_episode(frames, meta)
    return Path(path)


def tree_digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(path).rglob("*")):
        h.update(str(p.relative_to(path)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


ARGS = ["--pad-s", "0", "--min-s", "0.5"]


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    d = tmp_path_factory.mktemp("labels")
    return write(d / "src.zarr", [contact_episode(120, ((40, 80),), seed=0, image_size=4),
                                  contact_episode(150, ((20, 50), (90, 130)), seed=1, image_size=4)])


@pytest.mark.parametrize("name", ["out.zarr", "out.zarr.zip"])
def test_cli_writes_gap_labels_and_scores_them(src, tmp_path, capsys, name):
    before = tree_digest(src)
    dst, report = tmp_path / name, tmp_path / "r.json"
    assert main(["data", "label-support", str(src), str(dst), *ARGS, "--json", str(report)]) == 0
    out = capsys.readouterr().out
    a, b = ReplayBuffer.open(src), ReplayBuffer.open(dst)
    assert b.n_episodes == 2 and b.episode_ends.tolist() == a.episode_ends.tolist() and b.keys == a.keys
    expected = [(40, 80), (20, 50), (90, 130)]
    got = [tuple(s) for i in range(2) for s in sl.segments(b.get_episode(i)[SUPPORT_LABEL] == 1)]
    assert got == expected
    for i in range(2):
        ea, eb = a.get_episode(i), b.get_episode(i)
        for k in ea:
            if k != SUPPORT_LABEL:
                np.testing.assert_array_equal(ea[k], eb[k], err_msg=k)
        assert b.episode_meta(i).extra["support_label_from"]["on_n"] == 10.0
    # truth leads each press by 6 frames: recall = 110 / 128, precision 1
    r = json.loads(report.read_text())
    assert r["score"]["precision"] == pytest.approx(1.0) and r["score"]["recall"] == pytest.approx(110 / 128)
    assert "precision 1.000 recall 0.859" in out and f"wrote {dst}" in out
    assert r["per_episode"][1]["segments"] == [[20, 50], [90, 130]]
    assert tree_digest(src) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp build renamed away


def test_cli_segments_one_support_episode_per_segment(src, tmp_path, capsys):
    dst = tmp_path / "seg.zarr"
    assert main(["data", "label-support", str(src), str(dst), *ARGS, "--pad-s", "0.1,0", "--segments"]) == 0
    assert "3 support episodes, one per segment" in capsys.readouterr().out
    check(dst)  # a valid dataset for stage 2
    a, b = ReplayBuffer.open(src), ReplayBuffer.open(dst)
    ranges = [(0, 37, 80), (1, 17, 50), (1, 87, 130)]  # 0.1 s = 3 frames of padding before each press
    assert b.n_episodes == 3 and b.episode_lengths.tolist() == [e - s for _, s, e in ranges]
    for j, (i, s, e) in enumerate(ranges):
        src_ep, seg = a.get_episode(i), b.get_episode(j)
        meta = b.episode_meta(j)
        assert meta.role == "support" and meta.source == "teleop" and meta.stiffness == K
        assert meta.extra["segment_of"]["episode"] == i and meta.extra["segment_of"]["frames"] == [s, e]
        np.testing.assert_array_equal(seg[ACTION], src_ep[ACTION][s:e])
        np.testing.assert_array_equal(seg[POS], src_ep[POS][s:e])
        np.testing.assert_array_equal(seg["camera0_rgb"], src_ep["camera0_rgb"][s:e])
        np.testing.assert_allclose(seg[TIMESTAMP], src_ep[TIMESTAMP][s:e] - src_ep[TIMESTAMP][s])
        np.testing.assert_allclose(seg[START_POSE][0], np.r_[src_ep[POS][s], src_ep[ROT][s]], atol=1e-6)
        np.testing.assert_allclose(seg[END_POSE][0], np.r_[src_ep[POS][e - 1], src_ep[ROT][e - 1]], atol=1e-6)
        assert (seg[SUPPORT_LABEL] == 1).all()
        assert meta.start_time == pytest.approx(src_ep[TIMESTAMP][s])


def test_cli_refuses_a_handheld_episode_and_leaves_everything_as_it_was(tmp_path, capsys):
    src = write(tmp_path / "mixed.zarr", [contact_episode(seed=0), contact_episode(source="handheld", seed=1)])
    before = tree_digest(src)
    dst = tmp_path / "out.zarr"
    assert main(["data", "label-support", str(src), str(dst)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{src}: episode=1: key=action: no desired actions" in err and "handheld" in err
    assert not dst.exists() and tree_digest(src) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_refuses_existing_dst_without_overwrite(src, tmp_path, capsys):
    dst = tmp_path / "out.zarr"
    dst.mkdir()
    (dst / "keep.txt").write_text("mine")
    before = tree_digest(src)
    assert main(["data", "label-support", str(src), str(dst)]) == 2
    assert f"{dst}: already exists (use --overwrite)" in capsys.readouterr().err
    assert (dst / "keep.txt").read_text() == "mine" and tree_digest(src) == before
    assert main(["data", "label-support", str(src), str(dst), "--overwrite"]) == 0
    assert ReplayBuffer.open(dst).n_episodes == 2 and not (dst / "keep.txt").exists()
    assert main(["data", "label-support", str(src), str(src), "--overwrite"]) == 2
    assert "destination is the source" in capsys.readouterr().err and tree_digest(src) == before


def test_cli_missing_stiffness_suggests_the_fallback_flag(tmp_path, capsys):
    frames, meta = contact_episode(seed=0, stiffness=None)
    del frames[SUPPORT_LABEL]
    src = write(tmp_path / "nok.zarr", [(frames, meta)])
    dst = tmp_path / "out.zarr"
    assert main(["data", "label-support", str(src), str(dst)]) == 2
    err = capsys.readouterr().err
    assert f"{src}: episode=0: field=stiffness: not in the episode metadata; pass --stiffness N" in err
    assert main(["data", "label-support", str(src), str(dst), *ARGS, "--stiffness", "1000"]) == 0
    out = capsys.readouterr().out
    assert "no ground-truth support_label to score against" in out
    assert [tuple(s) for s in sl.segments(ReplayBuffer.open(dst).get_episode(0)[SUPPORT_LABEL] == 1)] == [(40, 80)]
    assert main(["data", "label-support", str(src), str(dst), "--overwrite", "--stiffness", "1,2"]) == 2
    assert "--stiffness '1,2': expected 1 or 3" in capsys.readouterr().err


def test_cli_help_defaults_are_the_labeller_defaults():
    from bridge.data.cli import _LABEL_DEFAULTS

    for name, value in asdict(sl.DEFAULTS).items():
        assert getattr(_LABEL_DEFAULTS, name) == value, name


def test_no_segments_is_an_error_for_segments_mode(tmp_path):
    src = write(tmp_path / "free.zarr", [contact_episode(contacts=())])
    with pytest.raises(DataError, match="no support segments found"):
        sl.label_buffer(src, tmp_path / "out.zarr", as_segments=True)
    assert not (tmp_path / "out.zarr").exists()


def test_recorded_labels_cut_the_same_set_into_the_clutch_segments(src, tmp_path):
    """labels="recorded": the segments the file's own labels mark (6 frames before each press here)."""
    from bridge.data.support_labels import label_buffer

    rep = label_buffer(src, tmp_path / "rec.zarr", as_segments=True, labels="recorded")
    b = ReplayBuffer.open(tmp_path / "rec.zarr")
    assert rep["segments"] == 3 and b.n_episodes == 3
    assert b.episode_lengths.tolist() == [80 - 34, 50 - 14, 130 - 84]
    assert b.episode_meta(0).extra["support_label_from"] == {"method": "recorded support_label"}
    with pytest.raises(ConfigError, match="labels='clutch'"):
        label_buffer(src, tmp_path / "x.zarr", labels="clutch")
