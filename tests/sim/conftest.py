import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def parked_pose():
    """A TCP pose well clear of every task's rig (pointing down), for hand-built states."""
    return np.r_[0.0, 0.25, 0.3, np.pi, 0, 0]
