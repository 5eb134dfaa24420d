"""Plate geometry and the pose generator: tilt angles to UR tool poses that rotate about the
plate centre.

Frames (named ``a_T_b``: pose of frame b in frame a, 4x4 homogeneous):

* ``base``: the UR base frame.
* ``tcp``: the tool centre point the robot controller reports (``getActualTCPPose``) and
  takes (``servoL``/``moveL`` targets).
* ``plate``: origin at the centre of the plate's top surface, x along the long side, y along
  the short side, z up the plate normal (the frame of the rest of urbop).

``tcp_T_plate`` (the tool offset) is fixed by the gripper; ``base_T_plate_home`` is the level
plate at the home pose. A tilt ``(tilt_x, tilt_y)`` (rad) is the plate's slope along its own
home axes: it turns the plate normal to ``n = (sin tilt_x, sin tilt_y, sqrt(1 - ...))``
(in the home plate frame) by the smallest rotation (axis in the plate plane, no yaw), so a ball
feels ``x'' = k g sin(tilt_x)`` exactly, and the rotation is about a **pivot** fixed in the home
plate frame (the plate centre, or the ball's centre a ball radius above it), which therefore
does not move. Poses are UR's ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in rad).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from urbop.robot.rotation import matrix_to_rotvec, rotvec_to_matrix

Pose6 = np.ndarray   # shape (6,): x, y, z (m), rx, ry, rz (rotation vector, rad), base frame


def pose_to_matrix(pose: Pose6 | list[float]) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64).reshape(6)
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T: np.ndarray) -> Pose6:
    out = np.empty(6)
    out[:3] = T[:3, 3]
    out[3:] = matrix_to_rotvec(T[:3, :3])
    return out


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def tilt_rotation(tilt_x: float, tilt_y: float) -> np.ndarray:
    """Rotation (3x3, in the home plate frame) that tilts the plate normal to
    ``(sin tilt_x, sin tilt_y, .)`` by the shortest path (rotation axis in the plate plane)."""
    sx, sy = math.sin(tilt_x), math.sin(tilt_y)
    s2 = sx * sx + sy * sy
    if s2 >= 1.0:
        raise ValueError(f"tilt ({tilt_x}, {tilt_y}) rad has no plate normal (sin^2 sum >= 1)")
    if s2 == 0.0:
        return np.eye(3)
    s = math.sqrt(s2)
    axis = np.array([-sy / s, sx / s, 0.0])      # along e_z x n
    angle = math.atan2(s, math.sqrt(1.0 - s2))   # atan2, not acos: exact for tiny tilts
    return rotvec_to_matrix(axis * angle)


def tilt_of_rotation(R_home_plate: np.ndarray) -> tuple[float, float]:
    """The tilt ``(tilt_x, tilt_y)`` of a plate orientation given in the home plate frame."""
    n = R_home_plate[:, 2]
    return math.asin(max(-1.0, min(1.0, n[0]))), math.asin(max(-1.0, min(1.0, n[1])))


@dataclass(frozen=True, eq=False)
class PlateGeometry:
    """Everything that turns a tilt into a TCP pose."""
    tcp_T_plate: np.ndarray        # 4x4, the tool offset
    base_T_plate_home: np.ndarray  # 4x4, level plate at home
    pivot_plate_m: np.ndarray      # (3,) pivot in the home plate frame

    def __post_init__(self) -> None:
        for name in ("tcp_T_plate", "base_T_plate_home"):
            T = np.asarray(getattr(self, name), dtype=np.float64)
            if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9):
                raise ValueError(f"{name} must be a rigid 4x4 transform")
            object.__setattr__(self, name, T)
        object.__setattr__(self, "pivot_plate_m", np.asarray(self.pivot_plate_m, dtype=np.float64).reshape(3))
        object.__setattr__(self, "_plate_T_tcp", invert(self.tcp_T_plate))
        object.__setattr__(self, "_home_T_base", invert(self.base_T_plate_home))

    @classmethod
    def from_home_tcp(cls, base_T_tcp_home: np.ndarray, tcp_T_plate: np.ndarray,
                      pivot: str = "plate", ball_radius_m: float = 0.02) -> "PlateGeometry":
        """Geometry whose home is the plate held at ``base_T_tcp_home``. ``pivot`` is "plate"
        (centre of the plate surface) or "ball" (a ball radius above it)."""
        if pivot not in ("plate", "ball"):
            raise ValueError(f"pivot must be 'plate' or 'ball', got {pivot!r}")
        base_T_plate = base_T_tcp_home @ tcp_T_plate
        pivot_m = np.array([0.0, 0.0, ball_radius_m if pivot == "ball" else 0.0])
        return cls(tcp_T_plate, base_T_plate, pivot_m)

    # -- forward: tilt -> pose ------------------------------------------------------------
    def base_T_plate(self, tilt_x: float, tilt_y: float) -> np.ndarray:
        R = tilt_rotation(tilt_x, tilt_y)
        p = self.pivot_plate_m
        home_T_plate = np.eye(4)
        home_T_plate[:3, :3] = R
        home_T_plate[:3, 3] = p - R @ p          # rotate about the pivot: it stays put
        return self.base_T_plate_home @ home_T_plate

    def tcp_pose(self, tilt_x: float, tilt_y: float) -> Pose6:
        """TCP pose ``[x, y, z, rx, ry, rz]`` (base frame) that tilts the plate by (tilt_x, tilt_y)."""
        return matrix_to_pose(self.base_T_plate(tilt_x, tilt_y) @ self._plate_T_tcp)  # type: ignore[attr-defined]

    @property
    def home_tcp_pose(self) -> Pose6:
        home = self.__dict__.get("_home_tcp_pose")
        if home is None:             # the streamer asks every tick: made once (the geometry is frozen)
            home = self.tcp_pose(0.0, 0.0)
            home.setflags(write=False)
            object.__setattr__(self, "_home_tcp_pose", home)
        return home

    # -- inverse: pose -> tilt ------------------------------------------------------------
    def tilt_of_tcp_pose(self, pose: Pose6 | list[float]) -> tuple[float, float]:
        """The plate tilt a TCP pose (as the arm reports it) gives."""
        base_T_plate = pose_to_matrix(pose) @ self.tcp_T_plate
        home_T_plate = self._home_T_base @ base_T_plate  # type: ignore[attr-defined]
        return tilt_of_rotation(home_T_plate[:3, :3])

    def pivot_in_base(self, pose: Pose6 | list[float]) -> np.ndarray:
        """Where the pivot point is, in the base frame, for a TCP pose."""
        base_T_plate = pose_to_matrix(pose) @ self.tcp_T_plate
        return (base_T_plate @ np.append(self.pivot_plate_m, 1.0))[:3]

    def level_error_rad(self, pose: Pose6 | list[float]) -> float:
        """Angle between the plate normal at ``pose`` and the base frame's z axis."""
        n = (pose_to_matrix(pose) @ self.tcp_T_plate)[:3, 2]
        return math.atan2(math.hypot(float(n[0]), float(n[1])), float(n[2]))


def tool_offset(offset_m: tuple[float, float, float], rpy_deg: tuple[float, float, float]) -> np.ndarray:
    """``tcp_T_plate`` from a translation (m, in the TCP frame) and roll-pitch-yaw (deg, about
    the TCP's fixed x, y, z axes)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = offset_m
    return T
