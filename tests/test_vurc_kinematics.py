"""UR3e kinematics of the virtual controller, checked against an independent formulation
(product of exponentials with the screw axes read off the arm's zero configuration by hand)
and by round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from urbop.sim.vurc import kinematics as kin
from urbop.sim.vurc.controller import HOME_DEG

D1, A2, A3, D4, D5, D6 = 0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921


def test_dh_parameters_are_the_published_ur3e_ones_not_the_cb3_ur3():
    assert kin.UR3E.d == (0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921)
    assert kin.UR3E.a == (0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0)
    assert kin.UR3E.alpha == pytest.approx((math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0))
    # the CB-series UR3 has d4 = 0.11235 and d6 = 0.0819
    assert kin.UR3E.d[3] != 0.11235 and kin.UR3E.d[5] != 0.0819


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _exp_twist(w, p, theta):
    """exp([S] theta) for a revolute joint with unit axis w through point p."""
    w = np.asarray(w, float)
    v = -np.cross(w, p)
    W = _skew(w)
    R = np.eye(3) + math.sin(theta) * W + (1 - math.cos(theta)) * W @ W
    t = (np.eye(3) * theta + (1 - math.cos(theta)) * W + (theta - math.sin(theta)) * W @ W) @ v
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# Screw axes at q = 0, from the geometry: the base joint turns about +z; shoulder, elbow and
# wrist 1 about -y through points along the (horizontal) arm; wrist 2 about -z; wrist 3 about -y.
SCREWS = [((0, 0, 1), (0, 0, 0)), ((0, -1, 0), (0, 0, D1)), ((0, -1, 0), (A2, 0, D1)),
          ((0, -1, 0), (A2 + A3, 0, D1)), ((0, 0, -1), (A2 + A3, -D4, D1)),
          ((0, -1, 0), (A2 + A3, -D4, D1 - D5))]
M = np.array([[1, 0, 0, A2 + A3], [0, 0, -1, -(D4 + D6)], [0, 1, 0, D1 - D5], [0, 0, 0, 1.0]])


def poe_fk(q):
    T = np.eye(4)
    for (w, p), th in zip(SCREWS, q):
        T = T @ _exp_twist(w, p, th)
    return T @ M


angles = st.lists(st.floats(-math.pi, math.pi, allow_nan=False), min_size=6, max_size=6)


@settings(max_examples=200, deadline=None)
@given(angles)
def test_forward_kinematics_matches_product_of_exponentials(q):
    assert np.allclose(np.array(kin.fk_flange(q)), poe_fk(q), atol=1e-12)


def test_zero_configuration_flange_position():
    assert kin.fk([0.0] * 6)[:3] == pytest.approx([A2 + A3, -(D4 + D6), D1 - D5], abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(angles)
@example([0.0, 0.0, 0.0, -2.875, 0.0, 0.0])        # wrist and elbow singular at once
@example([0.0, -0.375, math.pi, 0.0, 0.015625, 0.0])  # elbow folded (q3 = pi): found by hypothesis
def test_every_inverse_solution_reaches_the_pose_and_the_original_is_among_them(q):
    T = kin.fk_flange(q)
    sols = kin.ik_flange_all(T, q[5])
    assert sols
    for s in sols:
        # 1e-6: at the wrist singularity acos() loses half the digits of q5
        assert np.allclose(np.array(kin.fk_flange(s)), np.array(T), atol=1e-6)
    # away from the wrist and elbow singularities the original configuration is one of the
    # solutions (at q3 = 0 or pi, acos() of +-1 loses half the digits of q3 as well: a folded
    # elbow came back 1.0005e-6 rad off, while its pose still matched within 1e-6 m above)
    if abs(math.sin(q[4])) > 1e-3 and abs(math.sin(q[2])) > 1e-3:
        assert min(max(abs(math.remainder(a - b, 2 * math.pi)) for a, b in zip(s, q)) for s in sols) < 1e-6


@settings(max_examples=100, deadline=None)
@given(angles, st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6))
# near the shoulder singularity (Jacobian sigma_min 1.5e-4) the other shoulder solution is 0.006 rad
# from q and nearer to q_near: found by hypothesis
@example([0.0, 2.21875, -2.640625, 2.96875, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.03125])
def test_ik_picks_the_solution_nearest_qnear(q, dq):
    if abs(math.sin(q[4])) < 0.05:
        return                                    # wrist singularity: q6 not unique
    tcp = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]
    pose = kin.fk(q, tcp)
    near = [a + d for a, d in zip(q, dq)]
    sol = kin.ik(pose, near, tcp)
    assert sol is not None
    assert np.allclose(np.array(kin.fk(sol, tcp)), np.array(pose), atol=1e-6)
    # The chosen solution is the nearest to q_near: at least as near as q itself. (Near the
    # elbow singularity, q3 ~ 0, the other elbow solution can be nearer, legitimately.)
    def dist(a):
        return math.sqrt(sum(math.remainder(x - y, 2 * math.pi) ** 2 for x, y in zip(a, near)))
    assert dist(sol) <= dist(q) + 1e-6
    # And it is q itself unless another solution is as near (the other elbow near q3 ~ 0, the
    # other shoulder near the shoulder singularity, where the two come within a few mrad).
    others = [s for s in kin.ik_flange_all(kin.fk_flange(q), near[5])
              if max(abs(math.remainder(a - b, 2 * math.pi)) for a, b in zip(s, q)) > 1e-5]
    if abs(math.sin(q[2])) > 0.1 and all(dist(s) > dist(q) + 1e-6 for s in others):
        assert sol == pytest.approx(q, abs=1e-6)


def test_ik_of_an_unreachable_pose_is_none():
    assert kin.ik([1.0, 0.0, 0.2, 0.0, math.pi, 0.0], [0.0] * 6) is None


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(0, math.pi))
def test_rotation_vector_round_trip(axis, angle):
    n = math.sqrt(sum(a * a for a in axis))
    if n < 1e-3:
        return
    rv = [a / n * angle for a in axis]
    R = kin.rotvec_to_matrix(*rv)
    assert np.allclose(np.array(R) @ np.array(R).T, np.eye(3), atol=1e-12)
    back = kin.rotvec_to_matrix(*kin.matrix_to_rotvec(R))
    assert np.allclose(back, R, atol=1e-9)


def test_rotation_by_pi_keeps_a_stable_sign():
    R = kin.rotvec_to_matrix(math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0.0)
    assert kin.matrix_to_rotvec(R) == pytest.approx([math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0.0], abs=1e-9)


def test_pose_trans_and_inverse():
    a = [0.1, -0.2, 0.3, 0.2, -0.1, 0.4]
    b = [0.01, 0.02, -0.03, -0.3, 0.2, 0.1]
    ab = kin.pose_trans(a, b)
    expect = np.array(kin.pose_to_matrix(a)) @ np.array(kin.pose_to_matrix(b))
    assert np.allclose(np.array(kin.pose_to_matrix(ab)), expect, atol=1e-12)
    ident = kin.pose_trans(a, kin.pose_inv(a))
    assert ident == pytest.approx([0.0] * 6, abs=1e-12)


def test_home_points_the_flange_down_and_leaves_room_to_tilt_the_plate():
    q0 = [math.radians(v) for v in HOME_DEG]
    T = kin.fk_flange(q0)
    assert [T[0][2], T[1][2], T[2][2]] == pytest.approx([0, 0, -1], abs=1e-12)   # tool z straight down
    assert T[2][3] > 0.25                                                         # well above the table
    # tilt +-10 deg about a point 0.15 m below the flange (a plate held in the gripper)
    tcp = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]
    centre = kin.fk(q0, tcp)
    for ax in (-10, 0, 10):
        for ay in (-10, 0, 10):
            tilt = kin.rotvec_to_matrix(math.radians(ax), math.radians(ay), 0.0)
            R = np.array(tilt) @ np.array(kin.rotvec_to_matrix(*centre[3:]))
            pose = centre[:3] + kin.matrix_to_rotvec(R.tolist())
            q = kin.ik(pose, q0, tcp)
            assert q is not None and kin.joints_within_limits(q)
            assert max(abs(a - b) for a, b in zip(q, q0)) < math.radians(25)
            assert abs(math.sin(q[4])) > 0.8          # far from the wrist singularity
