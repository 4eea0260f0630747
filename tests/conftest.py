"""Suite-wide settings: deterministic, CPU-friendly, offscreen rendering."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _write_umi_zip(path, lengths=(40, 36), size=32, jpegxl=True):
    """A buffer written the way UMI's ``07_generate_replay_buffer.py`` writes one: only UMI's keys,
    float32 EE pose and gripper, float64 demo start/end poses (``np.empty_like`` of a float64 pose),
    SciPy rotation vectors (a pi-rotation exceeds pi once cast to float32), images of ``size`` px
    (JpegXl when ``jpegxl``) in a zip store, no metadata of ours."""
    import numpy as np
    import zarr
    from scipy.spatial.transform import Rotation

    from bridge.data.replay_buffer import image_compressor

    rng = np.random.default_rng(0)
    T = sum(lengths)
    t = np.arange(T) / 30.0
    pos = np.stack([0.4 + 0.05 * np.sin(t), 0.02 * np.cos(t), 0.3 - 0.01 * t], axis=1)
    # a gripper pointing down: SciPy gives exactly [pi, 0, 0]; float32 rounds it to 3.1415927 > pi
    down = Rotation.from_euler("x", 180, degrees=True)
    wobble = Rotation.from_rotvec(np.c_[np.zeros(T), 0.05 * np.sin(2 * t), np.zeros(T)])
    rot = (wobble * down).as_rotvec()
    rot[0] = down.as_rotvec()
    tcp = np.concatenate([pos, rot], axis=1)  # float64, as UMI computes it
    ends = np.cumsum(lengths)
    start_pose, end_pose = np.empty_like(tcp), np.empty_like(tcp)
    for s, e in zip(ends - np.asarray(lengths), ends):
        start_pose[s:e], end_pose[s:e] = tcp[s], tcp[e - 1]
    img = rng.integers(0, 255, size=(T, size, size, 3), dtype=np.uint8)
    codec = {"compressor": image_compressor("jpegxl")} if jpegxl else {}
    with zarr.ZipStore(str(path), mode="w") as store:
        root = zarr.group(store=store)
        data, meta = root.require_group("data"), root.require_group("meta")
        meta.array("episode_ends", ends.astype(np.int64), compressor=None)
        data.array("robot0_eef_pos", pos.astype(np.float32))
        data.array("robot0_eef_rot_axis_angle", rot.astype(np.float32))
        data.array("robot0_gripper_width", (0.05 + 0.02 * np.sin(t))[:, None].astype(np.float32))
        data.array("robot0_demo_start_pose", start_pose)
        data.array("robot0_demo_end_pose", end_pose)
        data.array("camera0_rgb", img, chunks=(1, size, size, 3), **codec)
    return path


@pytest.fixture(scope="session")
def write_umi_zip():
    """``write_umi_zip(path, lengths=(40, 36), size=32, jpegxl=True)``: a UMI-written buffer at ``path``."""
    return _write_umi_zip
