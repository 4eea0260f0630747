import numpy as np
import pytest

from bridge.data import features
from bridge.data.schema import START_POSE, WindowSpec
from bridge.errors import ConfigError, DataError
from bridge.runtime.history import HistoryConfig, ObsHistory
from bridge.runtime.timing import TimingConfig, action_timestamps, capture_time, schedule


def frame(k, fps=30.0, rgb=False):
    f = {
        "robot0_eef_pos": np.array([0.4 + 0.001 * k, 0.0, 0.3], np.float32),
        "robot0_eef_rot_axis_angle": np.array([np.pi, 0.0, 0.0], np.float32),
        "robot0_gripper_width": np.array([0.08], np.float32),
        "robot0_eef_force": np.array([0.0, 0.0, float(k)], np.float32),
        "timestamp": k / fps,
    }
    if rgb:
        f["camera0_rgb"] = np.full((8, 8, 3), k % 256, np.uint8)
    return f


# -- timing ---------------------------------------------------------------------------------------
def test_action_timestamps_are_obs_time_plus_i_dt():
    assert np.allclose(action_timestamps(2.0, 4, 0.1), [2.0, 2.1, 2.2, 2.3])


def test_stale_actions_are_dropped():
    a = np.arange(24 * 7, dtype=float).reshape(24, 7)
    ts = action_timestamps(1.0, 24, 0.1)
    s = schedule(a, ts, now=1.25, cfg=TimingConfig())
    assert s.n_dropped == 3  # 1.0, 1.1, 1.2 have passed
    assert np.allclose(s.send_times[0], 1.3) and np.array_equal(s.actions[0], a[3])
    s = schedule(a, ts, now=5.0, cfg=TimingConfig())
    assert s.empty and s.n_dropped == 24


def test_action_latency_shifts_send_times_and_drops_more():
    a = np.zeros((24, 7))
    ts = action_timestamps(1.0, 24, 0.1)
    s = schedule(a, ts, now=1.05, cfg=TimingConfig(action_latency_s=0.15))
    # sent 0.15 s ahead of its time; 1.0 and 1.1 and 1.2 (send 1.05) can no longer be on time
    assert s.n_dropped == 3
    assert np.allclose(s.send_times, ts[3:] - 0.15)


def test_observation_latency_is_subtracted():
    assert capture_time(3.0, TimingConfig(obs_latency_s=0.07)) == pytest.approx(2.93)
    with pytest.raises(ConfigError, match="obs_latency_s"):
        TimingConfig(obs_latency_s=-0.1)


# -- history --------------------------------------------------------------------------------------
def test_window_takes_frames_state_step_apart():
    h = ObsHistory(HistoryConfig(WindowSpec(fps=30, state_horizon=3, state_step=3)))
    for k in range(10):
        h.push(frame(k))
    w = h.window()
    assert w["robot0_eef_pos"].shape == (3, 3)
    assert np.allclose(w["robot0_eef_force"][:, 2], [3, 6, 9])  # frames 3, 6, 9
    assert np.allclose(w[START_POSE][:3], [0.4, 0.0, 0.3])
    st = features.state_features(w, use_force=True)
    assert st.shape == (3, 19) and np.all(np.isfinite(st))
    assert np.allclose(st[-1, :3], 0.0)  # current pose relative to itself


def test_window_pads_with_the_first_frame_at_the_start():
    h = ObsHistory()
    h.push(frame(0))
    h.push(frame(1))
    w = h.window()
    assert np.allclose(w["robot0_eef_force"][:, 2], [0, 0, 1])


def test_window_is_time_based_when_frames_are_missing():
    h = ObsHistory()
    for k in [0, 1, 2, 4, 5, 6, 7, 9]:  # frames 3 and 8 were dropped
        h.push(frame(k))
    w = h.window()
    # slots at frames 3, 6, 9 -> latest at or before: 2, 6, 9
    assert np.allclose(w["robot0_eef_force"][:, 2], [2, 6, 9])


def test_images_use_their_own_horizon_and_the_buffer_is_bounded():
    h = ObsHistory(HistoryConfig(WindowSpec(image_horizon=2, image_step=3)))
    for k in range(100):
        h.push(frame(k, rgb=True))
    w = h.window()
    assert w["camera0_rgb"].shape == (2, 8, 8, 3) and w["camera0_rgb"].dtype == np.uint8
    assert [int(im[0, 0, 0]) for im in w["camera0_rgb"]] == [96, 99]
    assert len(h) <= 9


def test_reset_and_start_pose():
    h = ObsHistory()
    h.push(frame(5))
    h.set_start_pose(np.array([1, 2, 3, 0, 0, 0]))
    assert np.allclose(h.window()[START_POSE], [1, 2, 3, 0, 0, 0])
    h.reset()
    assert len(h) == 0 and h.start_pose is None
    with pytest.raises(DataError, match="empty"):
        h.window()
    h.push(frame(7))
    assert np.allclose(h.start_pose[:3], frame(7)["robot0_eef_pos"])


def test_bad_frames_name_the_key():
    h = ObsHistory()
    f = frame(0)
    del f["robot0_gripper_width"]
    with pytest.raises(DataError, match="robot0_gripper_width"):
        h.push(f)
    f = frame(0)
    f["robot0_eef_pos"] = np.array([np.nan, 0, 0])
    with pytest.raises(DataError, match="robot0_eef_pos.*NaN"):
        h.push(f)
    h.push(frame(5))
    with pytest.raises(DataError, match="earlier"):
        h.push(frame(4))


def test_history_config_round_trips_and_reads_flat_metadata():
    cfg = HistoryConfig(WindowSpec(fps=15.0, state_horizon=2, state_step=4), use_images=False)
    assert HistoryConfig.from_dict(cfg.to_dict()) == cfg
    flat = {"fps": 15.0, "state_horizon": 2, "state_step": 4, "image_horizon": 1, "image_step": 3, "use_images": False}
    assert HistoryConfig.from_dict(flat) == cfg  # a server from before WindowSpec sent the fields flat
    h = ObsHistory(cfg)
    for k in range(12):
        h.push(frame(k), t=k / 15.0)
    assert np.allclose(h.window()["robot0_eef_force"][:, 2], [7, 11])  # 4 frames apart at 15 fps
