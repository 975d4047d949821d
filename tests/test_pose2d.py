"""Planar pose math (box2d_sim.pose2d), checked against values worked out by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from box2d_sim.pose2d import (
    compose,
    invert,
    pose2d_from_pose,
    pose2d_from_transform,
    quaternion_from_yaw,
    transform_points,
    wrap_angle,
    yaw_from_quaternion,
)

PI = math.pi


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (PI, PI),
        (-PI, PI),  # the half-open interval keeps +pi
        (3 * PI, PI),
        (1.5 * PI, -0.5 * PI),
        (-1.5 * PI, 0.5 * PI),
        (7.0, 7.0 - 2 * PI),
        (-7.0, -7.0 + 2 * PI),
        (2 * PI + 0.25, 0.25),
    ],
)
def test_wrap_angle_by_hand(angle, expected):
    assert wrap_angle(angle) == pytest.approx(expected, abs=1e-12)
    assert isinstance(wrap_angle(angle), float)


def test_wrap_angle_keeps_angles_in_range_bit_for_bit_and_works_on_arrays():
    inside = np.array([0.3, -3.0, 1e-300, -1e-300, PI, np.nextafter(-PI, 0.0)])
    np.testing.assert_array_equal(wrap_angle(inside), inside)
    np.testing.assert_allclose(wrap_angle(np.array([-PI, 4.0])), [PI, 4.0 - 2 * PI])


def test_compose_by_hand():
    # Rotated a quarter turn at (1, 2): its x axis is the parent's y axis.
    a = (1.0, 2.0, PI / 2)
    np.testing.assert_allclose(compose(a, (1.0, 0.0, 0.0)), (1.0, 3.0, PI / 2), atol=1e-12)
    # b = (0, 1) is the parent's -x direction; yaw pi/2 + pi = 3 pi/2 wraps to -pi/2.
    np.testing.assert_allclose(compose(a, (0.0, 1.0, PI)), (0.0, 2.0, -PI / 2), atol=1e-12)


def test_invert_by_hand():
    # x' = -cos(yaw) x - sin(yaw) y = -2, y' = sin(yaw) x - cos(yaw) y = 1.
    np.testing.assert_allclose(invert((1.0, 2.0, PI / 2)), (-2.0, 1.0, -PI / 2), atol=1e-12)
    assert invert((0.0, 0.0, PI))[2] == PI  # -pi is written +pi
    np.testing.assert_allclose(
        compose(invert((1.0, 2.0, PI / 2)), (1.0, 2.0, PI / 2)), (0.0, 0.0, 0.0), atol=1e-12
    )


def test_compose_and_invert_broadcast_over_rows():
    a = np.array([[1.0, 2.0, PI / 2], [0.0, 0.0, 0.0]])
    b = (1.0, 0.0, 0.0)
    assert compose(b, b).shape == (3,)
    out = compose(a, b)
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out, [[1.0, 3.0, PI / 2], [1.0, 0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(compose(invert(a), a), np.zeros((2, 3)), atol=1e-12)


def test_transform_points_by_hand():
    moved = transform_points([[1.0, 0.0], [0.0, 1.0]], (1.0, 2.0, PI / 2))
    np.testing.assert_allclose(moved, [[1.0, 3.0], [0.0, 2.0]], atol=1e-12)
    assert transform_points(np.zeros((0, 2)), (1.0, 2.0, 0.3)).shape == (0, 2)


def _quaternion(x, y, z, w):
    return SimpleNamespace(x=x, y=y, z=z, w=w)


def test_quaternion_by_hand():
    h = math.sqrt(0.5)
    assert quaternion_from_yaw(PI / 2) == pytest.approx((0.0, 0.0, h, h))
    assert yaw_from_quaternion(_quaternion(0.0, 0.0, h, h)) == pytest.approx(PI / 2)
    assert yaw_from_quaternion(_quaternion(0.0, 0.0, 1.0, 0.0)) == PI
    assert yaw_from_quaternion(_quaternion(0.0, 0.0, -1.0, 0.0)) == PI
    assert yaw_from_quaternion(_quaternion(-0.0, 0.0, 0.0, -1.0)) == pytest.approx(0.0)
    assert yaw_from_quaternion(_quaternion(0.0, 0.0, 0.0, 1.0)) == 0.0


def test_poses_from_message_like_objects():
    h = math.sqrt(0.5)
    pose = SimpleNamespace(
        position=SimpleNamespace(x=1, y=2, z=0), orientation=_quaternion(0.0, 0.0, h, h)
    )
    transform = SimpleNamespace(translation=pose.position, rotation=pose.orientation)
    for got in (pose2d_from_pose(pose), pose2d_from_transform(transform)):
        assert got == pytest.approx((1.0, 2.0, PI / 2))
        assert all(isinstance(v, float) for v in got)


angles = st.floats(-20.0, 20.0)
coords = st.floats(-50.0, 50.0)
poses = st.tuples(coords, coords, angles)


@given(angles)
def test_wrap_angle_is_in_range_and_a_whole_number_of_turns_away(angle):
    wrapped = wrap_angle(angle)
    assert -PI < wrapped <= PI
    turns = (angle - wrapped) / (2 * PI)
    assert turns == pytest.approx(round(turns), abs=1e-9)


@given(poses, poses)
def test_invert_undoes_compose(a, b):
    back = compose(invert(a), compose(a, b))
    np.testing.assert_allclose(back[:2], b[:2], atol=1e-9)
    assert math.cos(back[2] - b[2]) == pytest.approx(1.0, abs=1e-12)
    assert -PI < back[2] <= PI


@given(angles)
def test_quaternion_round_trip(yaw):
    q = _quaternion(*quaternion_from_yaw(yaw))
    assert yaw_from_quaternion(q) == pytest.approx(wrap_angle(yaw), abs=1e-9) or (
        abs(abs(wrap_angle(yaw)) - PI) < 1e-9
    )
