"""dtrack.se2: group laws, the ego-motion convention, interpolation and the REP-103 map."""
import math

import jax
import numpy as np
import pytest

from dtrack import se2


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(0, 5, (n, 2)), rng.uniform(-3, 3, (n, 1))], 1).astype(
        np.float32)


def test_compose_inverse_and_relative():
    a, b = _poses(2)
    np.testing.assert_allclose(se2.compose(a, se2.inverse(a)), 0.0, atol=1e-5)
    np.testing.assert_allclose(se2.compose(se2.compose(a, b), se2.inverse(b)), a, atol=1e-4)
    rel = se2.relative(a, b)
    np.testing.assert_allclose(se2.compose(a, rel), b, atol=1e-4)


def test_relative_is_the_motion_in_the_previous_frame():
    """Facing +Y (yaw +90 deg clockwise = to the right) and stepping 1 m that way is dx = 1."""
    prev = np.array([0.0, 0.0, math.pi / 2], np.float32)
    cur = np.array([0.0, 1.0, math.pi / 2], np.float32)
    np.testing.assert_allclose(se2.relative(prev, cur), [1.0, 0.0, 0.0], atol=1e-6)
    point = np.array([2.0, 0.0], np.float32)  # 2 m ahead of `prev`
    np.testing.assert_allclose(se2.to_parent(prev, point), [0.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(se2.to_local(prev, se2.to_parent(prev, point)), point, atol=1e-6)


def test_batched_by_vmap():
    a, b = _poses(5, 1), _poses(5, 2)
    batched = jax.vmap(se2.relative)(a, b)
    for k in range(5):
        np.testing.assert_allclose(batched[k], se2.relative(a[k], b[k]), atol=1e-5)


def test_interpolate_midpoint_and_shorter_arc():
    times = np.array([0.0, 1.0, 3.0])
    poses = np.array([[0.0, 0.0, 3.0], [2.0, 4.0, -3.0], [2.0, 4.0, -3.0]])
    mid = se2.interpolate(times, poses, 0.5)
    np.testing.assert_allclose(mid[:2], [1.0, 2.0])
    assert abs(abs(mid[2]) - math.pi) < 0.01  # through +-pi, not through 0
    np.testing.assert_allclose(se2.interpolate(times, poses, [-1.0, 5.0]), poses[[0, 2]])
    with pytest.raises(ValueError, match="strictly increasing"):
        se2.interpolate([0.0, 0.0], poses[:2], 0.0)


def test_from_ros_flips_y_and_yaw_and_is_an_involution():
    left = np.array([0.0, 1.0, math.pi / 2])  # REP-103: 1 m to the left, facing left
    np.testing.assert_allclose(se2.from_ros(left), [0.0, -1.0, -math.pi / 2])
    np.testing.assert_allclose(se2.to_ros(se2.from_ros(_poses(4))), _poses(4))
    ros_a, ros_b = np.array([1.0, 2.0, 0.3]), np.array([1.5, 2.5, 0.9])
    # the relative motion commutes with the conversion
    rel = se2.relative(se2.from_ros(ros_a), se2.from_ros(ros_b))
    c, s = math.cos(0.3), math.sin(0.3)
    ros_rel = [c * 0.5 + s * 0.5, -s * 0.5 + c * 0.5, 0.6]
    np.testing.assert_allclose(rel, se2.from_ros(np.array(ros_rel)), atol=1e-6)
