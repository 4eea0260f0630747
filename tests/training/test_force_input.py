"""An expert that reads the EE-frame force (``policy.use_force``): trained, saved, and stepped through
the runtime, the wrench reaches the network and a window without it is refused by name."""

import numpy as np
import pytest

from bridge.data.schema import FORCE, SCENE, START_POSE
from bridge.data.synthetic import make_buffer
from bridge.errors import DataError
from bridge.training import stages
from bridge.training.config import load_config

SCENE_DIM = 4
TINY_FORCE = {
    "policy": {"use_force": True, "encoder": {"dim": 32, "n_heads": 2},
               "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32], "num_inference_steps": 4}}},
    "train": {"batch_size": 32, "logging": {"progress_bar": False}},
}


@pytest.fixture(scope="module")
def force_policy(tmp_path_factory):
    from bridge.policy import BridgePolicy

    d = tmp_path_factory.mktemp("force")
    teleop = make_buffer(d / "teleop.zarr", 4, [80] * 4, source="teleop", role="full_teleop", scene_dim=SCENE_DIM,
                         seed=50, with_force=True)
    ckpt = stages.train_teleop(load_config("cpu/teleop", TINY_FORCE), [teleop], d / "teleop", steps=20)
    return BridgePolicy.from_pretrained(ckpt)


def _window(force_z: float | None):
    w = {"robot0_eef_pos": np.array([[0.0, 0, 0.2]] * 3, np.float32),
         "robot0_eef_rot_axis_angle": np.array([[np.pi, 0, 0]] * 3, np.float32),
         "robot0_gripper_width": np.full((3, 1), 0.02, np.float32),
         START_POSE: np.array([0.0, 0, 0.3, np.pi, 0, 0], np.float32),
         SCENE: np.zeros((3, SCENE_DIM), np.float32)}
    if force_z is not None:
        w[FORCE] = np.tile(np.array([0.0, 0.0, force_z], np.float32), (3, 1))
    return w


def test_the_force_is_an_input_of_the_saved_expert(force_policy):
    assert force_policy.cfg.use_force
    assert force_policy.metadata["use_force"] is True
    assert FORCE in force_policy.cfg.observation_keys()
    chunks = {}
    for fz in (0.0, 10.0):
        force_policy.reset(seed=3)
        chunks[fz] = force_policy.step(_window(fz), 0.0).actions
    force_policy.reset(seed=3)
    again = force_policy.step(_window(0.0), 0.0).actions
    np.testing.assert_allclose(again, chunks[0.0], atol=1e-6)  # same seed, same window: same chunk
    assert np.abs(chunks[10.0] - chunks[0.0]).max() > 1e-5  # only the force differs


def test_a_window_without_the_force_is_refused_by_key(force_policy):
    force_policy.reset(seed=0)
    with pytest.raises(DataError, match=FORCE):
        force_policy.step(_window(None), 0.0)


def test_teleop_data_without_force_stops_naming_the_buffer_and_key(tmp_path):
    bare = make_buffer(tmp_path / "no_force.zarr", 2, [40] * 2, source="teleop", role="full_teleop",
                       scene_dim=SCENE_DIM, seed=5)
    with pytest.raises(DataError, match=rf"no_force\.zarr: key={FORCE}: .*policy.use_force: false"):
        stages.train_teleop(load_config("cpu/teleop", TINY_FORCE), [bare], tmp_path / "out", steps=1)
    assert not (tmp_path / "out" / "policy").exists()


TINY_BASE = {"policy": {"encoder": {"dim": 32, "n_heads": 2},
                        "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32], "num_inference_steps": 4}}},
             "train": {"batch_size": 32, "logging": {"progress_bar": False}}}
TINY_SUPPORT_FORCE = {**TINY_BASE, "policy": {
    **TINY_BASE["policy"], "support": {"adapter": {"n_heads": 2}, "reads": "raw", "use_force": True,
                                       "head": {"down_dims": [16, 32], "num_inference_steps": 4}}}}


@pytest.fixture(scope="module")
def support_force_policy(tmp_path_factory):
    """A base trained on handheld data (no force) and a support expert, on teleop segments, that reads it."""
    from bridge.policy import BridgePolicy

    d = tmp_path_factory.mktemp("support_force")
    base_data = make_buffer(d / "base.zarr", 4, [60] * 4, source="handheld", role="base", scene_dim=SCENE_DIM, seed=7)
    sup_data = make_buffer(d / "support.zarr", 4, [60] * 4, source="teleop", role="support", scene_dim=SCENE_DIM,
                           seed=8, with_force=True)
    base = stages.train_base(load_config("cpu/base", TINY_BASE), [base_data], d / "base", steps=10)
    sup = stages.train_support(load_config("cpu/support", TINY_SUPPORT_FORCE), base, [sup_data], d / "support",
                               steps=20)
    return BridgePolicy.from_pretrained(sup)


def test_a_support_expert_reads_the_force_the_base_does_not(support_force_policy):
    p = support_force_policy
    assert not p.cfg.use_force and p.cfg.expert_force("support") and not p.cfg.expert_force("base")
    assert FORCE in p.cfg.observation_keys()  # the window carries it for the support expert
    assert p.experts["support"].adapter.state_dim == 19 and p.experts["base"].adapter.state_dim == 16
    # its normaliser: the base's state statistics, then the force's from its own data
    base_n, sup_n = (p.experts[e].normalizer.params["state"]["scale"] for e in ("base", "support"))
    assert sup_n.shape[-1] == 19
    np.testing.assert_array_equal(sup_n[..., :16], base_n)
    chunks = {}
    for pin in ("base", "support"):
        p.cfg.switching.pin = pin
        for fz in (0.0, 10.0):
            p.reset(seed=3)
            chunks[pin, fz] = p.step(_window(fz), 0.0).actions
    p.cfg.switching.pin = None
    np.testing.assert_allclose(chunks["base", 10.0], chunks["base", 0.0], atol=1e-6)  # the base does not read it
    assert np.abs(chunks["support", 10.0] - chunks["support", 0.0]).max() > 1e-5  # the support expert does


def test_support_force_needs_the_raw_reading():
    from bridge.errors import ConfigError
    from bridge.policy.config import ExpertConfig, PolicyConfig

    cfg = PolicyConfig.lowdim(SCENE_DIM)
    cfg.support = ExpertConfig(reads="latent", use_force=True)
    with pytest.raises(ConfigError, match="support.use_force: .*support.reads: raw"):
        cfg.validate()
