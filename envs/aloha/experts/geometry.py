"""Small rotation and vector helpers of the scripted experts (world frame, rotation matrices, metres / radians)."""

from __future__ import annotations

import math

import numpy as np

from lerobot_dagger.envs.aloha.ik import so3_exp, so3_log

#: Rotation by π about the gripper's local x (pointing) axis: the same grip with the two fingers swapped.
FLIP_X = np.diag([1.0, -1.0, -1.0])


def rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal rotation taking unit vector `a` onto unit vector `b` (identity when they are opposite)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c <= -0.999:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D vector: the same float as np.linalg.norm, without its per-call overhead (the
    experts take a few dozen per label)."""
    return math.sqrt(float(v @ v))


def wrap(a: float, period: float) -> float:
    """Wrap angle `a` into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


def yaw_about_up(rot: np.ndarray, period: float) -> float:
    """Yaw (rad) of an object's horizontal axes, modulo its symmetry `period`, whichever of its axes is up."""
    up = int(np.argmax(np.abs(rot[2])))
    horizontal = rot[:, (up + 1) % 3]
    return wrap(float(np.arctan2(horizontal[1], horizontal[0])), period)


def limit_pose(
    cur_pos: np.ndarray, cur_rot: np.ndarray, pos: np.ndarray, rot: np.ndarray, max_pos: float, max_rot: float
) -> tuple[np.ndarray, np.ndarray]:
    """Move from the current tool pose towards the target by at most (max_pos m, max_rot rad)."""
    delta = pos - cur_pos
    dist = norm(delta)
    if dist > max_pos:
        pos = cur_pos + delta * (max_pos / dist)
    err = so3_log(cur_rot.T @ rot)
    ang = norm(err)
    if ang > max_rot:
        rot = cur_rot @ so3_exp(err * (max_rot / ang))
    return pos, rot
