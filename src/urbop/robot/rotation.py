"""Rotation vectors (UR's ``rx, ry, rz``) to and from 3x3 matrices, without scipy.

The streamer turns a tilt into a pose, checks it and reads the arm's pose back as a tilt on
every tick (125 Hz in servo mode), a few conversions of one rotation each; through
``scipy.spatial.transform.Rotation`` each cost 16-57 us (its array-API layer, whatever the size),
here 2.6-3.8 us (``benchmarks/streamer.py``). These are the same conversions in plain arithmetic, with scipy's
conventions: the angle of a rotation vector is in [0, pi] (the quaternion's scalar part made
non-negative), exact near 0 and near pi. ``tests/test_rotation.py`` holds them to scipy.
"""

from __future__ import annotations

import math

import numpy as np


def rotvec_to_matrix(rv) -> np.ndarray:
    """The 3x3 rotation matrix of a rotation vector (Rodrigues' formula; a series near 0)."""
    x, y, z = float(rv[0]), float(rv[1]), float(rv[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        # sin(t)/t and (1 - cos(t))/t^2 by their series: exact to double precision here
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


def matrix_to_rotvec(R) -> np.ndarray:
    """The rotation vector (angle in [0, pi]) of a 3x3 rotation matrix, through its unit
    quaternion taken from the matrix's largest diagonal term (stable for every rotation)."""
    m00, m01, m02 = float(R[0][0]), float(R[0][1]), float(R[0][2])
    m10, m11, m12 = float(R[1][0]), float(R[1][1]), float(R[1][2])
    m20, m21, m22 = float(R[2][0]), float(R[2][1]), float(R[2][2])
    tr = m00 + m11 + m22
    big = max(tr, m00, m11, m22)
    if big == tr:
        w = 1.0 + tr
        x, y, z = m21 - m12, m02 - m20, m10 - m01
    elif big == m00:
        x = 1.0 + 2.0 * m00 - tr
        w, y, z = m21 - m12, m01 + m10, m02 + m20
    elif big == m11:
        y = 1.0 + 2.0 * m11 - tr
        w, x, z = m02 - m20, m01 + m10, m12 + m21
    else:
        z = 1.0 + 2.0 * m22 - tr
        w, x, y = m10 - m01, m02 + m20, m12 + m21
    if w < 0.0:                       # the same rotation, with its angle in [0, pi]
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    s = math.sqrt(x * x + y * y + z * z)           # sin(angle / 2)
    # angle / sin(angle / 2): s comes from the quaternion itself, exact also for tiny angles
    f = 2.0 * math.atan2(s, w) / s if s > 1e-300 else 2.0
    return np.array([x * f, y * f, z * f])
