"""Tests of core.geometry: property tests (hypothesis) plus worked examples by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from core import geometry as g
from core.errors import GeometryError

ATOL = 1e-9
EPS = 1e-3  # distance kept from the gimbal singularity and from the +-pi wrap-around

# --------------------------------------------------------------------------------------------------
# Strategies

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_poses(seed: int, n: int, trans_scale: float = 10.0) -> np.ndarray:
    """``(n, 4, 4)`` random rigid transforms (uniform rotations, Gaussian translations)."""
    rng = np.random.default_rng(seed)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix() if n else np.zeros((0, 3, 3))
    T[:, :3, 3] = rng.normal(scale=trans_scale, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def random_pose6(seed: int, shape: tuple[int, ...], small: bool = False) -> np.ndarray:
    """pose6 vectors with ``rx, rz`` in (-pi, pi) and ``ry`` in (-pi/2, pi/2), away from the edges."""
    rng = np.random.default_rng(seed)
    v = np.empty((*shape, 6))
    v[..., :3] = rng.normal(scale=2.0, size=(*shape, 3))
    if small:  # per-frame car motion
        v[..., 3:] = rng.uniform(-0.3, 0.3, size=(*shape, 3))
    else:
        v[..., 3] = rng.uniform(-np.pi + EPS, np.pi - EPS, size=shape)
        v[..., 4] = rng.uniform(-np.pi / 2 + EPS, np.pi / 2 - EPS, size=shape)
        v[..., 5] = rng.uniform(-np.pi + EPS, np.pi - EPS, size=shape)
    return v


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.angle(np.exp(1j * a))


def assert_pose6_close(a: np.ndarray, b: np.ndarray, atol: float = 1e-8) -> None:
    np.testing.assert_allclose(a[..., :3], b[..., :3], atol=atol)
    np.testing.assert_allclose(wrap(a[..., 3:] - b[..., 3:]), 0.0, atol=atol)


def rot_angle(R: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))


# --------------------------------------------------------------------------------------------------
# Representations


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(0, 20))
def test_pose6_matrix_pose6_round_trip(seed, n):
    v = random_pose6(seed, (n,))
    T = g.pose6_to_matrix(v)
    assert T.shape == (n, 4, 4)
    assert g.is_rigid(T, tol=1e-12) or n == 0
    assert_pose6_close(g.matrix_to_pose6(T), v)


pose6_arrays = hnp.arrays(
    np.float64,
    st.integers(1, 8).map(lambda n: (n, 6)),
    elements=st.floats(-np.pi + EPS, np.pi - EPS),
).map(lambda v: np.concatenate([v[:, :4], v[:, 4:5] / 2, v[:, 5:]], axis=1))


@settings(max_examples=60, deadline=None)
@given(v=pose6_arrays)
def test_pose6_round_trip_hypothesis_arrays(v):
    # Hypothesis-drawn values (zeros, tiny numbers, values near the edges of the ranges).
    assert_pose6_close(g.matrix_to_pose6(g.pose6_to_matrix(v)), v)


def test_gimbal_lock_still_round_trips_the_matrix():
    v = np.array([0.1, 0.2, 0.3, 0.4, np.pi / 2, -0.2])
    T = g.pose6_to_matrix(v)
    with pytest.warns(UserWarning, match="[Gg]imbal"):
        back = g.matrix_to_pose6(T)
    assert back[4] == pytest.approx(np.pi / 2)
    assert back[5] == 0.0  # scipy's choice; only rx - rz is determined
    np.testing.assert_allclose(g.pose6_to_matrix(back), T, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 20))
def test_matrix_pose6_matrix_round_trip(seed, n):
    T = random_poses(seed, n)
    v = g.matrix_to_pose6(T)
    assert v.shape == (n, 6)
    assert np.all(np.abs(v[:, 4]) <= np.pi / 2 + 1e-12)
    assert np.all(np.abs(v[:, [3, 5]]) <= np.pi + 1e-12)
    np.testing.assert_allclose(g.pose6_to_matrix(v), T, atol=ATOL)


def test_pose6_matches_scipy_convention():
    v = np.array([1.0, 2.0, 3.0, 0.1, -0.2, 0.3])
    T = g.pose6_to_matrix(v)
    Rx = Rotation.from_euler("x", 0.1).as_matrix()
    Ry = Rotation.from_euler("y", -0.2).as_matrix()
    Rz = Rotation.from_euler("z", 0.3).as_matrix()
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_batched_leading_dims():
    v = random_pose6(1, (2, 3, 5))
    T = g.pose6_to_matrix(v)
    assert T.shape == (2, 3, 5, 4, 4)
    np.testing.assert_allclose(T[1, 2, 3], g.pose6_to_matrix(v[1, 2, 3]))
    assert g.matrix_to_pose6(T).shape == (2, 3, 5, 6)
    assert g.invert(T).shape == (2, 3, 5, 4, 4)
    assert g.pose6_to_matrix(np.zeros((0, 6))).shape == (0, 4, 4)
    assert g.matrix_to_pose6(np.zeros((0, 4, 4))).shape == (0, 6)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_invert(seed, n):
    T = random_poses(seed, n)
    Ti = g.invert(T)
    np.testing.assert_allclose(Ti @ T, np.broadcast_to(np.eye(4), T.shape), atol=ATOL)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=ATOL)
    np.testing.assert_allclose(g.invert(Ti), T, atol=ATOL)


# --------------------------------------------------------------------------------------------------
# Worked examples


def test_yaw_90_degrees():
    # ry is yaw about the camera's down (y) axis: +90 deg turns the forward axis z onto +x
    # (i.e. the camera turns to its right, seen from above with y down).
    T = g.pose6_to_matrix([0, 0, 0, 0, np.pi / 2, 0])
    expected = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(T, expected, atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    # Four quarter turns make a full turn.
    np.testing.assert_allclose(g.compose(np.stack([T] * 4))[-1], np.eye(4), atol=1e-15)


def test_forward_translation_of_one_metre():
    step = g.pose6_to_matrix([0, 0, 1.0, 0, 0, 0])
    P = g.compose(np.stack([step] * 3))
    np.testing.assert_allclose(P[:, :3, 3], [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3]])
    np.testing.assert_allclose(g.relative_poses(P), np.stack([step] * 3))
    np.testing.assert_allclose(g.matrix_to_pose6(step), [0, 0, 1, 0, 0, 0])


def test_drive_forward_then_turn_then_forward():
    # 1 m forward, yaw +90 deg (turn right), 1 m forward: end at x = 1, z = 1 facing +x.
    fwd = g.pose6_to_matrix([0, 0, 1.0, 0, 0, 0])
    turn = g.pose6_to_matrix([0, 0, 0, 0, np.pi / 2, 0])
    P = g.compose(np.stack([fwd, turn, fwd]))
    np.testing.assert_allclose(P[-1, :3, 3], [1.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(P[-1, :3, 2], [1.0, 0.0, 0.0], atol=1e-15)
    # The same drive, mirrored, turns left and ends at x = -1.
    Pm = g.compose(g.mirror_x(np.stack([fwd, turn, fwd])))
    np.testing.assert_allclose(Pm[-1, :3, 3], [-1.0, 0.0, 1.0], atol=1e-15)
    # And reversed, it drives back from the end to the start.
    back = g.compose(g.reverse_relative(g.relative_poses(P)), start=P[-1])
    np.testing.assert_allclose(back[-1], np.eye(4), atol=1e-15)


def test_relative_pose_is_in_previous_camera_frame():
    # Camera 0 at the origin yawed +90 deg (looking along world +x); camera 1 is 2 m further
    # along world +x: in camera 0 that is 2 m straight ahead (z).
    P0 = g.pose6_to_matrix([0, 0, 0, 0, np.pi / 2, 0])
    P1 = P0.copy()
    P1[:3, 3] = [2.0, 0.0, 0.0]
    rel = g.relative_poses(np.stack([P0, P1]))
    np.testing.assert_allclose(rel[0], g.pose6_to_matrix([0, 0, 2.0, 0, 0, 0]), atol=1e-15)


def test_mirror_worked_example():
    v = np.array([0.5, -0.1, 1.2, 0.01, 0.02, -0.03])
    np.testing.assert_array_equal(g.mirror_x_pose6(v), [-0.5, -0.1, 1.2, 0.01, -0.02, 0.03])
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    T = g.pose6_to_matrix(v)
    np.testing.assert_allclose(g.mirror_x(T), M @ T @ M, atol=0)


# --------------------------------------------------------------------------------------------------
# Composition


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 30))
def test_compose_of_relative_is_identity(seed, n):
    P = random_poses(seed, n)
    np.testing.assert_allclose(g.compose(g.relative_poses(P), start=P[0]), P, atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(0, 30), with_start=st.booleans())
def test_relative_of_compose_is_identity(seed, n, with_start):
    rel = random_poses(seed, n, trans_scale=1.0)
    start = random_poses(seed + 1, 1)[0] if with_start else None
    P = g.compose(rel, start=start)
    assert P.shape == (n + 1, 4, 4)
    np.testing.assert_allclose(P[0], np.eye(4) if start is None else start)
    np.testing.assert_allclose(g.relative_poses(P), rel, atol=1e-8)


# --------------------------------------------------------------------------------------------------
# Horizontal flip


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(0, 10))
def test_mirror_twice_is_identity(seed, n):
    T = random_poses(seed, n)
    np.testing.assert_array_equal(g.mirror_x(g.mirror_x(T)), T)
    v = random_pose6(seed, (n,))
    np.testing.assert_array_equal(g.mirror_x_pose6(g.mirror_x_pose6(v)), v)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_mirror_pose6_agrees_with_matrix_form(seed, n):
    v = random_pose6(seed, (n,))
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    T = g.pose6_to_matrix(v)
    np.testing.assert_allclose(g.mirror_x(T), M @ T @ M, atol=0)
    np.testing.assert_allclose(g.pose6_to_matrix(g.mirror_x_pose6(v)), g.mirror_x(T), atol=ATOL)
    mirrored = g.mirror_x(T)
    assert g.is_rigid(mirrored)  # conjugation by a reflection keeps det R = +1


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 30))
def test_flipped_trajectory_is_trajectory_of_flipped_motion(seed, n):
    P = random_poses(seed, n)
    rebased = g.invert(P[0]) @ P  # identity start
    flipped_traj = g.mirror_x(rebased)
    np.testing.assert_allclose(g.compose(g.mirror_x(g.relative_poses(P))), flipped_traj, atol=1e-8)
    # Without re-basing it holds too, starting from the flipped first pose.
    np.testing.assert_allclose(
        g.compose(g.mirror_x(g.relative_poses(P)), start=g.mirror_x(P[0])), g.mirror_x(P), atol=1e-8
    )


# --------------------------------------------------------------------------------------------------
# Time reversal


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(0, 20))
def test_reverse_twice_is_identity(seed, n):
    rel = random_poses(seed, n)
    np.testing.assert_allclose(g.reverse_relative(g.reverse_relative(rel)), rel, atol=ATOL)
    v = random_pose6(seed, (n,), small=True)
    assert_pose6_close(g.reverse_relative_pose6(g.reverse_relative_pose6(v)), v)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n=st.integers(1, 30))
def test_reversed_motion_walks_trajectory_backwards(seed, n):
    P = random_poses(seed, n)
    rev = g.reverse_relative(g.relative_poses(P))
    np.testing.assert_allclose(g.compose(rev, start=P[-1]), P[::-1], atol=1e-8)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_reverse_pose6_agrees_with_matrix_form(seed, n):
    v = random_pose6(seed, (n,), small=True)
    expected = g.reverse_relative(g.pose6_to_matrix(v))
    np.testing.assert_allclose(g.pose6_to_matrix(g.reverse_relative_pose6(v)), expected, atol=ATOL)


def test_reverse_batched():
    rel = random_poses(3, 12).reshape(3, 4, 4, 4)
    rev = g.reverse_relative(rel)
    for b in range(3):
        np.testing.assert_allclose(rev[b], g.reverse_relative(rel[b]))
    v = random_pose6(3, (2, 5), small=True)
    assert g.reverse_relative_pose6(v).shape == (2, 5, 6)


# --------------------------------------------------------------------------------------------------
# Interpolation


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_interpolation_at_sample_times_returns_samples(seed, n):
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.01, 1.0, size=n)) + 100.0
    P = random_poses(seed, n)
    np.testing.assert_array_equal(g.interpolate_poses(times, P, times), P)


def test_interpolation_midpoint_of_pure_translation_is_mean():
    a = g.pose6_to_matrix([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    b = a.copy()
    b[:3, 3] = [3.0, -2.0, 5.0]
    out = g.interpolate_poses([0.0, 2.0], np.stack([a, b]), [1.0, 0.5])
    np.testing.assert_allclose(out[0, :3, 3], [2.0, 0.0, 4.0])
    np.testing.assert_allclose(out[1, :3, 3], [1.5, 1.0, 3.5])
    np.testing.assert_allclose(out[:, :3, :3], np.stack([a[:3, :3]] * 2), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, frac=st.floats(0.0, 1.0))
def test_interpolation_rotation_angle_is_proportional(seed, frac):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.01, 3.0)
    P0 = random_poses(seed, 1)[0]
    P1 = P0.copy()
    P1[:3, :3] = P0[:3, :3] @ Rotation.from_rotvec(angle * axis).as_matrix()
    mid = g.interpolate_poses([0.0, 1.0], np.stack([P0, P1]), [0.5, frac])
    d_mid = P0[:3, :3].T @ mid[0, :3, :3]
    assert rot_angle(d_mid) == pytest.approx(angle / 2, abs=1e-9)
    np.testing.assert_allclose(Rotation.from_matrix(d_mid).as_rotvec(), angle / 2 * axis, atol=1e-9)
    assert rot_angle(P0[:3, :3].T @ mid[1, :3, :3]) == pytest.approx(frac * angle, abs=1e-9)


def test_interpolation_yaw_midpoint_worked_example():
    P = g.pose6_to_matrix([[0, 0, 0, 0, 0, 0], [2.0, 0, 4.0, 0, np.pi / 2, 0]])
    mid = g.interpolate_poses([10.0, 20.0], P, [15.0])[0]
    np.testing.assert_allclose(mid, g.pose6_to_matrix([1.0, 0, 2.0, 0, np.pi / 4, 0]), atol=1e-12)


def test_interpolation_single_sample_and_empty_query():
    P = random_poses(0, 1)
    np.testing.assert_array_equal(g.interpolate_poses([3.0], P, [3.0, 3.0]), np.stack([P[0]] * 2))
    assert g.interpolate_poses([0.0, 1.0], random_poses(0, 2), []).shape == (0, 4, 4)


@pytest.mark.parametrize("query", [[-0.001], [0.5, 1.0001], [np.nan]])
def test_interpolation_out_of_range_raises(query):
    with pytest.raises(GeometryError):
        g.interpolate_poses([0.0, 1.0], random_poses(0, 2), query)


def test_interpolation_out_of_range_message_names_range():
    with pytest.raises(GeometryError, match=r"outside the sampled range \[0.0, 1.0\]"):
        g.interpolate_poses([0.0, 1.0], random_poses(0, 2), [2.0])


@pytest.mark.parametrize(
    ("times", "n_poses", "query"),
    [
        ([0.0, 0.0], 2, [0.0]),  # not strictly increasing
        ([1.0, 0.0], 2, [0.5]),  # decreasing
        ([0.0, 1.0, 2.0], 2, [0.5]),  # length mismatch
        ([[0.0, 1.0]], 2, [0.5]),  # times not 1-D
        ([0.0, 1.0], 2, [[0.5]]),  # query not 1-D
        ([], 0, []),  # no samples
    ],
)
def test_interpolation_bad_inputs_raise(times, n_poses, query):
    with pytest.raises(GeometryError):
        g.interpolate_poses(times, random_poses(0, n_poses), query)


# --------------------------------------------------------------------------------------------------
# Validation


def test_is_rigid_and_check_poses():
    T = random_poses(0, 5)
    assert g.is_rigid(T)
    assert g.is_rigid(T[0])
    assert g.check_poses(T) is not None
    bad = T.copy()
    bad[2, :3, :3] *= 1.01
    assert not g.is_rigid(bad)
    with pytest.raises(GeometryError, match=r"traj: matrix \(2,\).*not orthonormal"):
        g.check_poses(bad, name="traj")
    reflect = T.copy()
    reflect[1, :3, 0] *= -1
    assert not g.is_rigid(reflect)
    with pytest.raises(GeometryError, match="proper rotation"):
        g.check_poses(reflect)
    bottom = T.copy()
    bottom[0, 3, 0] = 0.5
    with pytest.raises(GeometryError, match="bottom row"):
        g.check_poses(bottom)
    nan = T.copy()
    nan[0, 0, 3] = np.nan
    assert not g.is_rigid(nan)
    with pytest.raises(GeometryError, match="NaN"):
        g.check_poses(nan)
    assert not g.is_rigid(np.eye(3))
    with pytest.raises(GeometryError, match=r"\(\.\.\., 4, 4\)"):
        g.check_poses(np.zeros((5, 3, 4)))
    # The tolerance is honoured: a 1e-5 perturbation is rigid only at a looser tolerance.
    near = T.copy()
    near[0, 0, 0] += 1e-5
    assert not g.is_rigid(near)
    assert g.is_rigid(near, tol=1e-4)


@pytest.mark.parametrize(
    ("fn", "arg", "expected"),
    [
        (g.pose6_to_matrix, np.zeros(5), r"\(\.\.\., 6\)"),
        (g.pose6_to_matrix, np.zeros((3, 7)), r"\(\.\.\., 6\)"),
        (g.pose6_to_matrix, "abc", "float64"),
        (g.matrix_to_pose6, np.zeros((3, 3)), r"\(\.\.\., 4, 4\)"),
        (g.invert, np.zeros((2, 3, 4)), r"\(\.\.\., 4, 4\)"),
        (g.relative_poses, np.eye(4), r"\(N, 4, 4\)"),
        (g.relative_poses, np.zeros((0, 4, 4)), r"N >= 1"),
        (g.relative_poses, np.zeros((2, 2, 4, 4)), r"\(N, 4, 4\)"),
        (g.compose, np.eye(4), r"\(N - 1, 4, 4\)"),
        (g.mirror_x, np.zeros(4), r"\(\.\.\., 4, 4\)"),
        (g.mirror_x_pose6, np.zeros((2, 3)), r"\(\.\.\., 6\)"),
        (g.reverse_relative, np.eye(4), r"\(\.\.\., N, 4, 4\)"),
        (g.reverse_relative_pose6, np.zeros(6), r"\(\.\.\., N, 6\)"),
    ],
)
def test_bad_shapes_raise(fn, arg, expected):
    with pytest.raises(GeometryError, match=expected):
        fn(arg)


def test_non_rigid_and_non_finite_inputs_raise():
    with pytest.raises(GeometryError, match="not orthonormal"):
        g.invert(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(GeometryError, match="not orthonormal"):
        g.relative_poses(np.zeros((3, 4, 4)) + np.diag([1.0, 1.0, 0.0, 1.0]))
    with pytest.raises(GeometryError, match="NaN"):
        g.pose6_to_matrix([0, 0, np.inf, 0, 0, 0])
    with pytest.raises(GeometryError, match=r"start.*\(4, 4\)"):
        g.compose(random_poses(0, 2), start=np.eye(3))
    # Rounded (KITTI-like) rotations are accepted by the algebra.
    rounded = np.round(random_poses(0, 4), 6)
    assert g.relative_poses(rounded).shape == (3, 4, 4)


def test_inputs_are_not_modified():
    P = random_poses(0, 6)
    copy = P.copy()
    g.compose(g.relative_poses(P), start=P[0])
    g.reverse_relative(P)
    g.mirror_x(P)
    g.interpolate_poses(np.arange(6.0), P, [0.5, 5.0])
    np.testing.assert_array_equal(P, copy)


# --------------------------------------------------------------------------------------------------
# Torch


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_pose6_to_matrix_torch_matches_numpy(seed, n):
    v = random_pose6(seed, (2, n))
    T = g.pose6_to_matrix_torch(torch.from_numpy(v))
    assert T.dtype == torch.float64 and T.shape == (2, n, 4, 4)
    np.testing.assert_allclose(T.numpy(), g.pose6_to_matrix(v), atol=1e-12)
    T32 = g.pose6_to_matrix_torch(torch.from_numpy(v).float())
    assert T32.dtype == torch.float32
    np.testing.assert_allclose(T32.numpy(), g.pose6_to_matrix(v), atol=1e-5)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 10))
def test_matrix_to_pose6_torch_matches_numpy(seed, n):
    T = random_poses(seed, n)
    v = g.matrix_to_pose6_torch(torch.from_numpy(T)).numpy()
    assert_pose6_close(v, g.matrix_to_pose6(T), atol=1e-10)


@settings(max_examples=20, deadline=None)
@given(seed=seeds, b=st.integers(1, 3), n=st.integers(0, 15))
def test_compose_torch_matches_numpy(seed, b, n):
    rel = random_poses(seed, b * n, trans_scale=1.0).reshape(b, n, 4, 4)
    P = g.compose_torch(torch.from_numpy(rel))
    assert P.shape == (b, n + 1, 4, 4)
    for i in range(b):
        np.testing.assert_allclose(P[i].numpy(), g.compose(rel[i]), atol=1e-10)


@settings(max_examples=20, deadline=None)
@given(seed=seeds, b=st.integers(1, 3), n=st.integers(1, 10))
def test_mirror_and_reverse_torch_match_numpy(seed, b, n):
    v = random_pose6(seed, (b, n), small=True)
    vt = torch.from_numpy(v)
    np.testing.assert_array_equal(g.mirror_x_pose6_torch(vt).numpy(), g.mirror_x_pose6(v))
    rev = g.reverse_relative_pose6_torch(vt).numpy()
    assert rev.shape == (b, n, 6)
    assert_pose6_close(rev, g.reverse_relative_pose6(v), atol=1e-10)
    # Large angles too (away from gimbal lock).
    big = random_pose6(seed, (b, n))
    assert_pose6_close(
        g.reverse_relative_pose6_torch(torch.from_numpy(big)).numpy(),
        g.reverse_relative_pose6(big),
        atol=1e-7,
    )


def test_torch_gradients():
    v = torch.from_numpy(random_pose6(0, (3,))).requires_grad_(True)
    assert torch.autograd.gradcheck(g.pose6_to_matrix_torch, (v,))
    small = torch.from_numpy(random_pose6(1, (2, 4), small=True)).requires_grad_(True)
    assert torch.autograd.gradcheck(g.reverse_relative_pose6_torch, (small,))
    assert torch.autograd.gradcheck(g.mirror_x_pose6_torch, (small,))
    rel = g.pose6_to_matrix_torch(small)
    assert torch.autograd.gradcheck(g.compose_torch, (rel,))
    # A loss on the composed trajectory back-propagates to the pose6 inputs.
    leaf = torch.from_numpy(random_pose6(2, (2, 5), small=True)).requires_grad_(True)
    g.compose_torch(g.pose6_to_matrix_torch(leaf))[:, -1, :3, 3].square().sum().backward()
    assert leaf.grad is not None and torch.isfinite(leaf.grad).all() and leaf.grad.abs().sum() > 0


@pytest.mark.parametrize(
    ("fn", "arg", "expected"),
    [
        (g.pose6_to_matrix_torch, torch.zeros(3, 5), r"\(\.\.\., 6\)"),
        (g.pose6_to_matrix_torch, np.zeros(6), "torch.Tensor"),
        (g.matrix_to_pose6_torch, torch.zeros(3, 4), r"\(\.\.\., 4, 4\)"),
        (g.compose_torch, torch.zeros(5, 4, 4), r"\(B, N, 4, 4\)"),
        (g.compose_torch, torch.zeros(2, 5, 3, 4), r"\(B, N, 4, 4\)"),
        (g.mirror_x_pose6_torch, torch.zeros(2, 3), r"\(\.\.\., 6\)"),
        (g.reverse_relative_pose6_torch, torch.zeros(6), r"\(B, N, 6\)"),
    ],
)
def test_torch_bad_shapes_raise(fn, arg, expected):
    with pytest.raises(GeometryError, match=expected):
        fn(arg)


def test_relative_pose6_is_the_checked_chain_bit_for_bit():
    rng = np.random.default_rng(3)
    for n in (2, 5, 11):
        P = g.pose6_to_matrix(rng.normal(size=(n, 6)) * [3, 0.3, 3, 0.2, 1.0, 0.2])
        for reverse in (False, True):
            for mirror in (False, True):
                rel = g.relative_poses(P)
                if reverse:
                    rel = g.reverse_relative(rel)
                if mirror:
                    rel = g.mirror_x(rel)
                np.testing.assert_array_equal(
                    g.relative_pose6(P, reverse=reverse, mirror=mirror),
                    g.matrix_to_pose6(rel),
                )


def test_rigid_mask_marks_each_matrix():
    P = g.pose6_to_matrix(np.random.default_rng(0).normal(size=(6, 6)))
    P[1, 0, 0] = np.nan
    P[2, :3, :3] *= 1.01  # not orthonormal
    P[3, 3, 0] = 0.5  # bottom row
    P[4, :3, 0] *= -1  # a reflection: det -1
    np.testing.assert_array_equal(g.rigid_mask(P), [True, False, False, False, False, True])
    assert g.rigid_mask(np.zeros((0, 4, 4))).shape == (0,)
    with pytest.raises(GeometryError, match=r"expected shape \(N, 4, 4\)"):
        g.rigid_mask(np.eye(4))
