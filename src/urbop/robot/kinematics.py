"""The UR3e's joint speeds for a planned TCP motion: a check made before every send.

Pure functions on ndarrays. Forward kinematics from Universal Robots' published DH parameters of
the UR3e and the geometric Jacobian at the joint angles the arm reports; the TCP offset need not
be known, since it follows from the reported joints and the reported TCP pose. The joint speeds
of a step from one TCP pose to the next in ``dt`` are ``J(q)^-1`` times the step's twist.

Units: metres, radians, seconds.
"""

from __future__ import annotations

import math

import numpy as np

from urbop.robot.rotation import matrix_to_rotvec, rotvec_to_matrix

# Universal Robots' DH parameters of the UR3e (standard DH: Rz(q) Tz(d) Tx(a) Rx(alpha)).
UR3E_D = (0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921)
UR3E_A = (0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0)
UR3E_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
# UR3e technical specification: 180 deg/s for base, shoulder and elbow, 360 deg/s for the wrists.
UR3E_JOINT_SPEED_MAX_RAD_S = (math.pi, math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
# Below this smallest singular value (m or rad per rad) the Jacobian says nothing useful.
SINGULAR_SIGMA = 1e-6


def _dh(q: float, d: float, a: float, alpha: float) -> np.ndarray:
    c, s = math.cos(q), math.sin(q)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([[c, -s * ca, s * sa, a * c], [s, c * ca, -c * sa, a * s], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])


def frames(q_rad: np.ndarray) -> list[np.ndarray]:
    """base_T_i for i = 0 (base) .. 6 (flange)."""
    out = [np.eye(4)]
    for i in range(6):
        out.append(out[-1] @ _dh(float(q_rad[i]), UR3E_D[i], UR3E_A[i], UR3E_ALPHA[i]))
    return out


def jacobian_at_point(q_rad: np.ndarray, point_m: np.ndarray) -> np.ndarray:
    """6x6 geometric Jacobian (rows: linear velocity of ``point_m`` (base frame), angular velocity)."""
    T = frames(q_rad)
    J = np.empty((6, 6))
    px, py, pz = float(point_m[0]), float(point_m[1]), float(point_m[2])
    for i in range(6):
        Ti = T[i]
        zx, zy, zz = float(Ti[0, 2]), float(Ti[1, 2]), float(Ti[2, 2])
        dx, dy, dz = px - float(Ti[0, 3]), py - float(Ti[1, 3]), pz - float(Ti[2, 3])
        # z x (point - origin), written out: np.cross costs ~15 us a call (every streamer tick)
        J[0, i], J[1, i], J[2, i] = zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx
        J[3, i], J[4, i], J[5, i] = zx, zy, zz
    return J


def joint_speeds(q_rad: np.ndarray, pose_from: np.ndarray, pose_to: np.ndarray, dt_s: float) -> np.ndarray | None:
    """Joint speeds (rad/s) for moving the TCP from ``pose_from`` to ``pose_to`` (UR poses,
    base frame) in ``dt_s``, linearised at the joints ``q_rad``; None where the Jacobian is
    singular (or the joints are not finite), i.e. when no estimate can be made."""
    q = np.asarray(q_rad, dtype=np.float64)
    a, b = np.asarray(pose_from, dtype=np.float64), np.asarray(pose_to, dtype=np.float64)
    if q.shape != (6,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return None
    J = jacobian_at_point(q, a[:3])
    if np.linalg.svd(J, compute_uv=False)[-1] < SINGULAR_SIGMA:
        return None
    w = matrix_to_rotvec(rotvec_to_matrix(b[3:]) @ rotvec_to_matrix(a[3:]).T)
    twist = np.concatenate([b[:3] - a[:3], w]) / dt_s
    return np.linalg.solve(J, twist)


def joint_speed_ratio(qd_rad_s: np.ndarray, limits_rad_s=UR3E_JOINT_SPEED_MAX_RAD_S, margin: float = 0.5) -> float:
    """The largest ``|qd_i| / (margin * limit_i)``: above 1, the step is too fast."""
    return float(max(abs(float(v)) / (margin * lim) for v, lim in zip(qd_rad_s, limits_rad_s)))
