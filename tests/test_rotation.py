"""urbop.robot.rotation against scipy's Rotation: the same matrices and rotation vectors (angle
in [0, pi]) for random rotations and for the hard cases near 0 and near pi (the tool of a plate
held face up points down: its rotation vector is near pi)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from urbop.robot.geometry import PlateGeometry
from urbop.robot.rotation import matrix_to_rotvec, rotvec_to_matrix


def _cases() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    out = list(Rotation.random(3000, random_state=3).as_rotvec())
    for angle in (0.0, 1e-300, 1e-15, 1e-9, 1e-6, 1e-3, 0.3, 1.0, 2.5, math.pi - 1e-2, math.pi - 1e-5,
                  math.pi - 1e-8, math.pi - 1e-12):
        for _ in range(40):
            axis = rng.normal(size=3)
            out.append(axis / np.linalg.norm(axis) * angle)
    for axis in np.eye(3):
        out += [axis * math.pi, -axis * math.pi, axis * 1e-20]
    return out


CASES = _cases()


def test_rotvec_to_matrix_is_scipys():
    worst = max(float(np.abs(rotvec_to_matrix(rv) - Rotation.from_rotvec(rv).as_matrix()).max()) for rv in CASES)
    assert worst < 1e-14


def test_matrix_to_rotvec_is_scipys_and_the_same_rotation():
    for rv in CASES:
        M = Rotation.from_rotvec(rv).as_matrix()
        ours = matrix_to_rotvec(M)
        # always the same rotation, and an angle in [0, pi]
        assert np.abs(rotvec_to_matrix(ours) - M).max() < 1e-14, rv
        assert np.linalg.norm(ours) <= math.pi + 1e-12
        ref = Rotation.from_matrix(M).as_rotvec()
        if np.linalg.norm(ref) < math.pi - 1e-6:
            # away from pi the vector is unique: scipy's, to rounding
            assert np.abs(ours - ref).max() < 1e-13, (rv, ours, ref)


@pytest.mark.parametrize("tilt_deg", [(0.0, 0.0), (7.0, 0.0), (0.0, -7.0), (4.9, 4.9), (0.01, -0.02)])
def test_the_tool_pose_of_a_tilt_matches_the_scipy_construction(tilt_deg):
    # The home tool points down (rx = pi): the case where a sign slip would swing the tool.
    home = np.eye(4)
    home[:3, :3] = Rotation.from_rotvec([math.pi, 0.0, 0.0]).as_matrix()
    home[:3, 3] = (0.3, -0.1, 0.35)
    offset = np.eye(4)
    offset[:3, 3] = (0.0, 0.0, 0.05)
    geom = PlateGeometry.from_home_tcp(home, offset)
    tx, ty = (math.radians(a) for a in tilt_deg)
    pose = geom.tcp_pose(tx, ty)
    T = geom.base_T_plate(tx, ty) @ np.linalg.inv(offset)
    assert np.allclose(pose[:3], T[:3, 3], atol=1e-12)
    assert np.abs(Rotation.from_rotvec(pose[3:]).as_matrix() - T[:3, :3]).max() < 1e-12
    back = geom.tilt_of_tcp_pose(pose)
    assert abs(back[0] - tx) < 1e-12 and abs(back[1] - ty) < 1e-12
