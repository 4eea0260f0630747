"""`bridge sim` commands and wrist-camera recording."""

import numpy as np
import pytest

from bridge.cli import main
from bridge.data.replay_buffer import ReplayBuffer
from bridge.sim import make_env
from bridge.sim.demos import generate


def test_cli_demos_and_clear_errors(tmp_path, capsys):
    out = tmp_path / "sup.zarr"
    assert main(["sim", "demos", "--task", "battery", "--kind", "support", "--n", "1", "--out", str(out),
                 "--seed", "3"]) == 0
    assert "kept 1/1" in capsys.readouterr().out
    assert ReplayBuffer.open(out).n_episodes == 1
    # refusing to overwrite is a one-line user error (exit 2), not a traceback
    assert main(["sim", "demos", "--task", "battery", "--kind", "support", "--n", "1", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["sim", "demos", "--task", "battery", "--kind", "handheld", "--n", "0", "--out",
                 str(tmp_path / "p.zarr")]) == 2
    assert "--n must be positive" in capsys.readouterr().err


def test_camera_recording_and_device_look(tmp_path):
    out = tmp_path / "rgb.zarr"
    r = generate("battery", "support", 1, seed=2, out=out, image_size=32, progress=False)
    assert r.kept == 1
    ep = ReplayBuffer.open(out).get_episode(0)
    assert ep["camera0_rgb"].shape[1:] == (32, 32, 3) and ep["camera0_rgb"].dtype == np.uint8
    assert len(ep["camera0_rgb"]) == len(ep["timestamp"])
    assert ep["camera0_rgb"].std() > 5  # a real image, not a blank buffer
    env = make_env("battery", obs_mode="rgb", image_size=64, seed=0)
    imgs = {}
    for dev in ("robot", "handheld"):
        obs, _ = env.reset(seed=0, options={"device": dev, "start": "pre_insert"})
        imgs[dev] = obs["camera0_rgb"].astype(float)
    env.close()
    # the fingers are in view and coloured differently on the two devices
    changed = (np.abs(imgs["robot"] - imgs["handheld"]).max(axis=-1) > 30).mean()
    assert changed > 0.01


def test_make_env_rejects_unknown_task():
    from bridge.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown sim task"):
        make_env("juggling")
