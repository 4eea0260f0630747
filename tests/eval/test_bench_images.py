"""Image benches end to end: `bridge bench --preset paper` (its own configs, shrunk from the command
line) and the cpu_rgb preset, both recording the wrist camera, training on it and rolling out in rgb.

Sizes: two demos per dataset, two steps per stage, one 2-s trial per position, on one core.
"""

import json

import numpy as np
import pytest
import yaml

pytest.importorskip("bridge.sim.demos")
pytest.importorskip("bridge.training.stages")

from bridge.cli import main  # noqa: E402
from bridge.data.replay_buffer import ReplayBuffer  # noqa: E402
from bridge.data.schema import RGB, SCENE  # noqa: E402
from bridge.errors import ConfigError  # noqa: E402
from bridge.eval import bench  # noqa: E402
from bridge.eval.presets import get_preset  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# what any tiny bench needs: sizes, steps, trials, a short rollout, no fault re-runs, one process
TINY = ["--task", "battery", "--no-progress", "--steps", "2", "--scale", "0", "--trials", "1", "--workers", "1",
        "--preset-set", "min_demos=2", "--preset-set", "eval_demos=2", "--preset-set", "max_teleop=2",
        "--preset-set", "batch_size=4", "--preset-set", "max_episode_s=2", "--preset-set", "max_fault_retries=0"]
# the paper's configs (DINOv2 ViT-S/14 at 518 px from the hub, U-Nets [128, 256, 512] / [96, 192, 384])
# shrunk: a random-init 1-layer DINOv2 of width 32 on 28-px images, U-Nets [16, 32, 64]
PAPER_SHRUNK = ["--preset-set", "image_size=32", "--set", "policy.encoder.weights=null",
                "--set", "policy.encoder.image_size=28", "--set", "policy.encoder.dim=48",
                "--set", "policy.encoder.n_queries=4", "--set", "policy.encoder.perceiver_blocks=1",
                "--set", "policy.encoder.dino_overrides={hidden_size: 32, num_hidden_layers: 1, "
                         "num_attention_heads: 2, intermediate_size: 64, patch_size: 14}",
                "--set", "policy.base.head.down_dims=[16, 32, 64]",
                "--set", "policy.support.head.down_dims=[16, 32, 64]",
                "--set", "train.num_workers=0"]


def _check_image_bench(out, image_size: int) -> dict:
    results = json.loads((out / "results.json").read_text())
    for m in bench.METHODS:
        r = results["battery"][m]
        assert r["trials"] == 3, m  # one trial per L-C-R position, each run once
        assert all(t["attempt"] == 0 for t in r["trials_detail"]), m
    for role in ("eval", "base", "support", "full_teleop"):
        rb = ReplayBuffer.open(out / "battery" / "data" / f"{role}.zarr")
        assert RGB in rb, role
        assert rb.array(RGB).shape[1:] == (image_size, image_size, 3), role
        frames = np.asarray(rb.array(RGB)[:5])
        assert frames.dtype == np.uint8 and frames.std() > 1.0, role  # rendered, not blank
    assert f"{image_size}-px wrist-camera images" in results["_meta"]["note"]
    return results


def test_paper_preset_runs_end_to_end_on_its_own_configs_shrunk(tmp_path):
    out = tmp_path / "paper"
    assert main(["bench", "--preset", "paper", "--out", str(out), *TINY, *PAPER_SHRUNK]) == 0
    _check_image_bench(out, 32)
    for name in ("router", "teleop", "mix"):
        meta = json.loads((out / "battery" / "ckpt" / name / "policy" / "config.json").read_text())
        cfg = meta["config"]
        assert cfg["mode"] == "rgb" and cfg["encoder"]["image_size"] == 28, name
        assert cfg["encoder"]["dino_overrides"]["hidden_size"] == 32, name
        assert cfg["encoder"]["dino_overrides"]["num_hidden_layers"] == 1, name
        # the paper's head config, only its widths shrunk
        assert cfg["base"]["head"]["down_dims"] == [16, 32, 64] and cfg["base"]["head"]["kernel_size"] == 5, name
        if name != "router":  # the baselines' training configs keep their single expert
            train_cfg = yaml.safe_load((out / "battery" / "ckpt" / name / "config.yaml").read_text())
            assert train_cfg["policy"]["support"] is None and train_cfg["policy"]["router"] is None, name
    bridge_cfg = json.loads((out / "battery" / "ckpt" / "router" / "policy" / "config.json").read_text())["config"]
    assert bridge_cfg["support"]["head"]["down_dims"] == [16, 32, 64]
    assert bridge_cfg["support"]["target"] == "desired"
    # the overrides are part of the recorded preset: a resume with other ones is refused
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["preset"]["name"] == "paper" and manifest["preset"]["steps"]["base"] == 2
    assert manifest["preset"]["config_overrides"]["policy"]["encoder"]["weights"] is None
    assert main(["bench", "--preset", "paper", "--out", str(out), *TINY]) == 2


def test_cpu_rgb_preset_trains_and_evaluates_on_images_only(tmp_path, capsys):
    out = tmp_path / "cpu_rgb"
    assert main(["bench", "--preset", "cpu_rgb", "--out", str(out), *TINY]) == 0
    _check_image_bench(out, get_preset("cpu_rgb").image_size)
    # the sim records its scene state, but the image policy has no input for it
    assert SCENE in ReplayBuffer.open(out / "battery" / "data" / "base.zarr")
    cfg = json.loads((out / "battery" / "ckpt" / "router" / "policy" / "config.json").read_text())["config"]
    assert cfg["mode"] == "rgb" and cfg["encoder"]["scene_dim"] == 0
    assert cfg["encoder"]["dino_overrides"]["patch_size"] == 14
    trials = json.loads((out / "battery" / "eval" / "bridge.json").read_text())
    assert len(trials) == 3 and all(t["steps"] >= 1 for t in trials)  # the policy was called in the rollouts


def test_preset_overrides_are_checked():
    p = get_preset("cpu_rgb")
    q = p.override({"steps": 7, "config_overrides": {"train": {"num_workers": 0}}})
    assert q.steps == dict.fromkeys(("base", "support", "router", "teleop", "mix"), 7) and p.steps["base"] == 5000
    assert p.override({"steps": {"router": 3}}).steps == {**p.steps, "router": 3}
    assert q.override({"config_overrides": {"train": {"seed": 1}}}).config_overrides == \
        {"train": {"num_workers": 0, "seed": 1}}
    assert bench.training_config(q, "base").train.num_workers == 0
    # a section a stage's file switches off stays off: the single-expert baselines get no support expert
    wide = p.override({"config_overrides": {"policy": {"support": {"head": {"down_dims": [8, 16, 32]}}}}})
    assert bench.training_config(wide, "support").policy.support.head.down_dims == [8, 16, 32]
    assert bench.training_config(wide, "teleop").policy.support is None
    assert bench.training_config(wide, "mix").policy.support is None
    with pytest.raises(ConfigError, match="no field 'stepz'"):
        p.override({"stepz": 1})
    with pytest.raises(ConfigError, match="obs_mode"):
        p.override({"obs_mode": "depth"})
    # a preset whose observations are not what its configs read is refused before any data is made
    with pytest.raises(ConfigError, match="obs_mode='lowdim' but configs/cpu_rgb/base.yaml has policy.mode='rgb'"):
        bench.check_obs_mode(p.override({"obs_mode": "lowdim"}))
    bench.check_obs_mode(get_preset("paper"))
    bench.check_obs_mode(get_preset("cpu"))


def test_cpu_rgb_configs_train_bridge_on_a_umi_file_as_it_is(tmp_path, write_umi_zip):
    """The cpu_rgb configs as shipped (only steps and batch size changed): base on a UMI file, support
    on sim teleop segments with 56-px images, router on both; the policy then steps on a 96-px frame."""
    from bridge.policy import BridgePolicy
    from bridge.sim import demos
    from bridge.training import stages
    from bridge.training.config import load_config

    umi = write_umi_zip(tmp_path / "dataset.zarr.zip", size=96, jpegxl=False)  # images larger than the 56 px
    sup = tmp_path / "support.zarr"
    demos.generate("battery", "support", 2, 3, str(sup), image_size=56, progress=False)
    quick = {"train": {"max_steps": 2, "batch_size": 4, "val_every_steps": 2, "checkpoint_every_steps": 2,
                       "optim": {"warmup_steps": 1}, "logging": {"progress_bar": False}},
             "router": {"steps": 2, "batch_size": 16}}
    cfg = {stage: load_config(f"cpu_rgb/{stage}", quick) for stage in ("base", "support", "router")}
    assert cfg["router"].router.knn.use_privileged is False
    base = stages.train_base(cfg["base"], [str(umi)], str(tmp_path / "base"))
    support = stages.train_support(cfg["support"], str(base), [str(sup)], str(tmp_path / "support"))
    router = stages.train_router(cfg["router"], str(base), str(support), [str(umi)], [str(sup)],
                                 str(tmp_path / "router"))
    policy = BridgePolicy.from_pretrained(router)
    assert policy.cfg.mode == "rgb" and policy.cfg.support is not None and policy.router is not None
    ep = ReplayBuffer.open(umi).get_episode(0)
    k = [0, 3, 6]
    window = {key: ep[key][k] for key in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")}
    window["robot0_demo_start_pose"] = ep["robot0_demo_start_pose"][0]
    window["camera0_rgb"] = ep["camera0_rgb"][[6]]  # 96 px: resized to the encoder's 56 by the processor
    out = policy.step(window, 0.2)
    assert out.actions.shape == (policy.cfg.window.action_horizon, 7) and np.isfinite(out.actions).all()
