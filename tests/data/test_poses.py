"""Property tests for the SE(3) helpers: every representation change round-trips."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bridge.data import features, poses, schema

finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
# rotation vectors with |r| < pi (axis-angle is unique there)
rotvecs = arrays(np.float64, (3,), elements=finite).map(
    lambda v: v / max(np.linalg.norm(v), 1e-9) * min(np.linalg.norm(v) * 3.0, np.pi - 1e-3))
positions = arrays(np.float64, (3,), elements=st.floats(-2.0, 2.0, allow_nan=False, width=64))
poses6 = st.tuples(positions, rotvecs).map(lambda t: np.concatenate(t))


@settings(max_examples=200, deadline=None)
@given(rotvecs)
def test_rotvec_mat_round_trip(r):
    m = poses.rotvec_to_mat(r)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(m) > 0
    np.testing.assert_allclose(poses.mat_to_rotvec(m), r, atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(rotvecs)
def test_rot6d_is_first_two_rows_and_round_trips(r):
    m = poses.rotvec_to_mat(r)
    d6 = poses.mat_to_rot6d(m)
    np.testing.assert_allclose(d6, m[:2, :].reshape(6))  # UMI's row convention
    np.testing.assert_allclose(poses.rot6d_to_mat(d6), m, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(rotvecs, arrays(np.float64, (6,), elements=st.floats(-0.05, 0.05, allow_nan=False, width=64)))
def test_rot6d_gram_schmidt_projects_noisy_input_to_a_rotation(r, noise):
    m = poses.rot6d_to_mat(poses.mat_to_rot6d(poses.rotvec_to_mat(r)) + noise)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(poses6, poses6)
def test_relative_absolute_round_trip(p, base):
    T, B = poses.pose_to_mat(p), poses.pose_to_mat(base)
    rel = poses.to_relative(T, B)
    np.testing.assert_allclose(poses.from_relative(rel, B), T, atol=1e-9)
    np.testing.assert_allclose(poses.invert(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(poses.mat_to_pose(T), p, atol=1e-7)
    np.testing.assert_allclose(poses.pose9_to_mat(poses.mat_to_pose9(T)), T, atol=1e-9)
    # relative to itself is the identity
    np.testing.assert_allclose(poses.to_relative(B, B), np.eye(4), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(poses6, st.lists(poses6, min_size=1, max_size=6), st.lists(st.floats(0, 0.1), min_size=6, max_size=6))
def test_actions_relative_round_trip(cur, future, grip):
    future = np.stack(future)
    g = np.asarray(grip[: len(future)])
    rel = features.actions_to_relative(cur, future, g)
    assert rel.shape == (len(future), 10) and rel.dtype == np.float32
    back, g2 = features.relative_to_actions(cur, rel)
    np.testing.assert_allclose(poses.pose_to_mat(back), poses.pose_to_mat(future), atol=1e-5)
    np.testing.assert_allclose(g2, g, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(st.lists(poses6, min_size=3, max_size=3), poses6, poses6)
def test_state_features_invariant_to_world_frame(window, start, world):
    """Relative features do not change when the whole scene moves (what makes SLAM drift harmless)."""
    window = np.stack(window)
    W = poses.pose_to_mat(world)
    moved = poses.mat_to_pose(W @ poses.pose_to_mat(window))
    moved_start = poses.mat_to_pose(W @ poses.pose_to_mat(start))
    g = np.full((3, 1), 0.05)

    def feats(w, s):
        return features.state_features({"robot0_eef_pos": w[:, :3], "robot0_eef_rot_axis_angle": w[:, 3:],
                                        "robot0_gripper_width": g, schema.START_POSE: s})

    a, b = feats(window, start), feats(moved, moved_start)
    assert a.shape == (3, 16)
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(a[-1, :9], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)  # current pose = identity


def test_interpolate_poses_hits_knots_and_clamps():
    times = np.array([0.0, 1.0])
    ps = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, np.pi / 2]], dtype=float)
    out = poses.interpolate_poses(times, ps, np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(out[1], ps[0], atol=1e-12)
    np.testing.assert_allclose(out[3], ps[1], atol=1e-12)
    np.testing.assert_allclose(out[0], ps[0], atol=1e-12)
    np.testing.assert_allclose(out[2], [0.5, 0, 0, 0, 0, np.pi / 4], atol=1e-12)


def test_rot6d_of_degenerate_outputs_is_still_a_rotation():
    """Parallel rows (a rollout produced [-0.06, 0.06, 0.06] twice) or a zero row must not give a
    singular matrix: the pose conversion downstream would raise mid-episode."""
    bad = np.array([[-0.056, 0.056, 0.056, -0.056, 0.056, 0.056],    # identical rows
                     [0.3, 0.0, 0.0, -0.6, 0.0, 0.0],                # antiparallel
                     [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],                 # zero first row
                     [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])                # nothing at all
    m = poses.rot6d_to_mat(bad)
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-9)
    np.testing.assert_allclose(m[0, 0], np.array([-1.0, 1.0, 1.0]) / np.sqrt(3), atol=1e-9)  # known row kept
    np.testing.assert_allclose(m[2, 1], [0.0, 1.0, 0.0], atol=1e-9)
    poses.mat_to_rotvec(m)  # scipy accepts them
