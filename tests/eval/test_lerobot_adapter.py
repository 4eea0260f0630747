"""The LeRobot peer's conversions against our own sampler and processor, on a recorded sim episode.

Needs no LeRobot: the export is read back with pyarrow at the offsets ``delta_timestamps`` asks a
LeRobotDataset for (clamped to the episode, as LeRobot pads), and the run-time side runs through
:class:`LeRobotPeerPolicy` with a backend that answers fixed chunks (the network is not under test).
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from bridge.data import schema
from bridge.data.convert import DATA_PATH, umi_to_lerobot
from bridge.data.normalizer import Normalizer
from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.schema import WindowSpec
from bridge.eval import peer_adapter as A
from bridge.policy.processor import ExpertProcessor

WINDOW = WindowSpec()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One scripted full-teleop battery episode from the sim, and its LeRobot export."""
    from bridge.sim.demos import generate

    root = tmp_path_factory.mktemp("peer")
    generate("battery", "teleop", 1, seed=3, out=root / "teleop.zarr", progress=False)
    umi_to_lerobot(root / "teleop.zarr", root / "lerobot")
    return root / "teleop.zarr", root / "lerobot"


def _export_columns(folder) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    table = pq.read_table(folder / DATA_PATH.format(chunk_index=0, file_index=0))
    return {name: np.asarray(table.column(name).to_pylist()) for name in table.column_names}


def _lerobot_windows(cols: dict[str, np.ndarray], fps: float) -> dict[str, np.ndarray]:
    """What LeRobotDataset returns for every frame at ``delta_timestamps``: frames clamped to the
    episode, ``action_is_pad`` past its end."""
    ep = cols["episode_index"]
    n = len(ep)
    first = np.searchsorted(ep, ep, side="left")
    last = np.searchsorted(ep, ep, side="right") - 1
    out = {}
    for key, offsets in A.delta_timestamps(WINDOW).items():
        steps = np.rint(np.asarray(offsets) * fps).astype(int)
        idx = np.arange(n)[:, None] + steps[None]
        out[key] = cols[key][np.clip(idx, first[:, None], last[:, None])]
        if key == A.ACTION:
            out["action_is_pad"] = idx > last[:, None]
    out[A.EXPORT_START] = cols[A.EXPORT_START]
    return out


def test_delta_timestamps_are_our_window():
    d = A.delta_timestamps(WINDOW)
    assert np.allclose(d[A.EXPORT_STATE], [-6 / 30, -3 / 30, 0.0])
    assert d[A.EXPORT_SCENE] == d[A.EXPORT_STATE]
    assert np.allclose(d[A.ACTION], np.arange(24) * 3 / 30)
    assert A.EXPORT_SCENE not in A.delta_timestamps(WINDOW, scene=False)


def test_training_batch_equals_our_sampler(recorded):
    """Export -> LeRobot windows -> training_batch gives, frame for frame, the state features,
    scene and relative desired actions our teleop base trains on."""
    zarr, folder = recorded
    cols = _export_columns(folder)
    assert cols["action_is_desired"].all()
    win = _lerobot_windows(cols, WINDOW.fps)
    batch = A.training_batch(win[A.EXPORT_STATE], win[A.ACTION], win[A.EXPORT_START], win[A.EXPORT_SCENE])
    ds = SequenceDataset(zarr, SamplerConfig(window=WINDOW), target="desired")
    assert len(ds) == len(cols["index"])
    for i in range(0, len(ds), 7):
        raw = ds.raw_sample(i)
        np.testing.assert_allclose(batch[A.OBS_STATE][i], raw["state"], atol=1e-5)
        np.testing.assert_allclose(batch[A.ACTION][i], raw["action"], atol=1e-5)
        np.testing.assert_allclose(batch[A.OBS_ENV][i], raw["scene"], atol=1e-6)
        np.testing.assert_array_equal(win["action_is_pad"][i], raw["action_is_pad"])
    assert win["action_is_pad"][-1, 1:].all() and not win["action_is_pad"][0].any()


class _FixedChunks:
    """A backend answering given relative chunks and keeping what it was sent."""

    def __init__(self, chunks):
        self.chunks = np.asarray(chunks)
        self.sent = []

    def infer(self, state, env_state, noise):
        self.sent.append((state, env_state, noise))
        return self.chunks[: len(state)]


def _live_window(zarr, t: int) -> dict[str, np.ndarray]:
    """The run-time window at frame ``t`` from the recording (our schema keys, oldest first)."""
    from bridge.data.replay_buffer import ReplayBuffer

    rb = ReplayBuffer.open(zarr)
    idx = np.maximum(t - np.arange(WINDOW.state_horizon - 1, -1, -1) * WINDOW.state_step, 0)
    win = {k: np.asarray(rb.array(k)[:][idx]) for k in (schema.POS, schema.ROT, schema.GRIPPER, schema.SCENE)}
    win[schema.START_POSE] = np.asarray(rb.array(schema.START_POSE)[t])
    return win


def test_runtime_round_trip_against_our_processor(recorded):
    """Live window -> the peer's inputs equal the training features of that frame; the peer's
    relative chunk -> our PolicyOutput equals our processor's postprocess and gives back the
    recorded desired actions at our timestamps."""
    zarr, folder = recorded
    ds = SequenceDataset(zarr, SamplerConfig(window=WINDOW), target="desired")
    t = 150
    raw = ds.raw_sample(t)
    window = _live_window(zarr, t)
    backend = _FixedChunks(raw["action"][None])
    scene_dim = window[schema.SCENE].shape[-1]
    policy = A.LeRobotPeerPolicy(backend, WINDOW, scene_dim)
    policy.reset(0)
    obs = policy.observation(window)
    np.testing.assert_allclose(obs[A.OBS_STATE], raw["state"], atol=1e-5)
    np.testing.assert_allclose(obs[A.OBS_ENV], raw["scene"], atol=1e-6)

    out = policy.step(window, t / WINDOW.fps)
    state, env_state, noise = backend.sent[-1]
    assert state.shape == (1, 3, 16) and env_state.shape == (1, 3, scene_dim) and noise.shape == (1, 24, 10)

    from bridge.policy.config import PolicyConfig

    cfg = PolicyConfig(mode="lowdim", window=WINDOW)
    proc = ExpertProcessor.for_policy(cfg, Normalizer.identity({"state": 16, "action": 10}))
    import torch

    ours, ts = proc.postprocess(torch.as_tensor(raw["action"]), window, t / WINDOW.fps)
    np.testing.assert_allclose(out.actions, ours, atol=1e-9)
    np.testing.assert_allclose(out.timestamps, ts)
    np.testing.assert_allclose(out.timestamps, t / WINDOW.fps + np.arange(24) * 0.1)
    from bridge.data.replay_buffer import ReplayBuffer

    desired = np.asarray(ReplayBuffer.open(zarr).array(schema.ACTION)[:])
    frames = t + np.arange(24) * WINDOW.action_step
    np.testing.assert_allclose(out.actions[:, :3], desired[frames, :3], atol=1e-5)
    np.testing.assert_allclose(out.actions[:, 6], desired[frames, 6], atol=1e-6)
    from scipy.spatial.transform import Rotation

    err = (Rotation.from_rotvec(out.actions[:, 3:6]).inv() * Rotation.from_rotvec(desired[frames, 3:6])).magnitude()
    assert err.max() < 1e-4


def test_streams_draw_their_own_noise(recorded):
    """A stream's initial noise depends on its seed only, not on the batch it is stepped in."""
    zarr, _ = recorded
    window = _live_window(zarr, 60)
    backend = _FixedChunks(np.zeros((3, 24, 10)))
    a = A.LeRobotPeerPolicy(backend, WINDOW, window[schema.SCENE].shape[-1])
    b, c = a.fork(), a.fork()
    a.reset(5), b.reset(7), c.reset(5)
    outs = A.LeRobotPeerPolicy.step_batch([a, b], [window, window], [2.0, 2.0])
    c.step(window, 2.0)
    batched, alone = backend.sent[0][2], backend.sent[1][2]
    np.testing.assert_array_equal(batched[0], alone[0])
    assert not np.allclose(batched[0], batched[1])
    assert len(outs) == 2 and outs[0].actions.shape == (24, 7)


def test_pipe_messages_round_trip():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array(3)}
    stream = io.BytesIO(A.pack(msg) + A.pack({"c": np.ones(2)}))
    got = A.read_message(stream)
    np.testing.assert_array_equal(got["a"], msg["a"])
    assert int(got["b"]) == 3
    assert A.read_message(stream)["c"].shape == (2,)
    assert A.read_message(stream) is None
