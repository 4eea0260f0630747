"""Checkpoints written by an earlier version still load and act the same.

``fixtures/ckpt_format1`` holds two tiny policies saved as ``bridge-policy/1`` (a low-dim BRIDGE
policy with non-identity normalisers whose router switches to support and back over the stored
sequence, and an rgb base-only policy with a tiny DINOv2) and ``golden_steps.npz``: the windows fed
to ``policy.step`` on a seeded run and what it returned.  Outputs pass through vectorised kernels,
so actions and gates are compared with tolerances.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from bridge.data import schema
from bridge.policy import BridgePolicy

FIXTURES = Path(__file__).parent / "fixtures" / "ckpt_format1"
WINDOW_KEYS = {"pos": schema.POS, "rot": schema.ROT, "grip": schema.GRIPPER, "start": schema.START_POSE,
               "scene": schema.SCENE, "rgb": schema.RGB}


def stored_run(name):
    golden = np.load(FIXTURES / "golden_steps.npz")
    prefix = f"{name}/window/"
    stacks = {WINDOW_KEYS[k[len(prefix):]]: golden[k] for k in golden.files if k.startswith(prefix)}
    n = len(golden[f"{name}/t"])
    windows = [{k: v[i] for k, v in stacks.items()} for i in range(n)]
    return golden, windows


@pytest.mark.parametrize("name", ["lowdim_bridge", "rgb_base"])
def test_format1_checkpoint_loads_and_steps_as_before(name):
    torch.set_num_threads(1)
    golden, windows = stored_run(name)
    policy = BridgePolicy.from_pretrained(FIXTURES / name)
    policy.reset(seed=int(golden[f"{name}/seed"]))
    outs = [policy.step(w, float(t)) for w, t in zip(windows, golden[f"{name}/t"])]
    assert [o.expert for o in outs] == list(golden[f"{name}/expert"])
    assert [o.switched for o in outs] == list(golden[f"{name}/switched"])
    np.testing.assert_allclose(np.stack([o.timestamps for o in outs]), golden[f"{name}/timestamps"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.stack([o.gate for o in outs]), golden[f"{name}/gate"], rtol=0, atol=1e-5)
    # sixteen denoising steps in fp32 round differently on other CPUs (~1e-5 between a Xeon and an AVX2 EPYC)
    np.testing.assert_allclose(np.stack([o.actions for o in outs]), golden[f"{name}/actions"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(np.stack([o.gains.K for o in outs]), golden[f"{name}/stiffness"], rtol=0, atol=1e-9)


def test_the_stored_run_exercises_switching():
    golden, _ = stored_run("lowdim_bridge")
    experts = list(golden["lowdim_bridge/expert"])
    assert "support" in experts and experts.index("support") > 0
    assert int(golden["lowdim_bridge/switched"].sum()) >= 2  # into support and back out
