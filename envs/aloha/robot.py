"""The simulated ALOHA robot: qpos layout of the two arms, start pose, and the action / actuator mapping.

The 14-D action and joint-state layout (`ACTION_DIM`, `MOTOR_NAMES`, `GRIPPER_DIMS`) is the dataset schema's,
declared in `lerobot_dagger.schema`; this module holds what only the simulation needs, as in gym-aloha / ACT.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_dagger.schema import ACTION_DIM, GRIPPER_DIMS

#: Arm names in action order (left arm first).
ARMS = ("left", "right")
#: qpos size of both 8-DoF arms (6 joints + 2 finger slides each); the objects' free joints follow.
N_ARM_QPOS = 16
#: qpos indices of each arm's 6 joints (its 2 finger slides follow them).
ARM_QPOS = {"left": np.arange(0, 6), "right": np.arange(8, 14)}
#: Arm start pose (the first N_ARM_QPOS qpos values), as in gym-aloha / ACT.
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239], dtype=np.float64
)

#: Puppet gripper finger-slide range (m) used to (un)normalize the gripper action / state, as in gym-aloha.
GRIPPER_POSITION_OPEN = 0.05800
GRIPPER_POSITION_CLOSE = 0.01844


def normalize_gripper_position(x):
    """Finger slide position (m) → normalized gripper opening (0 closed, 1 open)."""
    return (x - GRIPPER_POSITION_CLOSE) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def unnormalize_gripper_position(x):
    """Normalized gripper opening → finger slide position (m)."""
    return x * (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE) + GRIPPER_POSITION_CLOSE


def normalize_gripper_velocity(x):
    return x / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def agent_vector(q: np.ndarray, gripper_fn) -> np.ndarray:
    """(nq,) qpos or qvel → (14,) agent vector: per arm 6 joints + the normalized left finger slide."""
    return np.concatenate([q[0:6], [gripper_fn(q[6])], q[8:14], [gripper_fn(q[14])]])


def action_to_ctrl(action: np.ndarray) -> np.ndarray:
    """(14,) agent action → (16,) actuator controls (the finger pair of each gripper moves symmetrically)."""
    left_g = unnormalize_gripper_position(action[6])
    right_g = unnormalize_gripper_position(action[13])
    return np.concatenate([action[0:6], [left_g, -left_g], action[7:13], [right_g, -right_g]])


def action_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float64 (14,) limits of the action: the arm joints' from the position actuators' ctrlrange,
    the grippers' from the finger actuators' ctrlrange as normalized openings."""
    ctrl_range = model.actuator_ctrlrange  # (16, 2): left 6 joints + 2 fingers, right 6 joints + 2 fingers
    low, high = np.empty(ACTION_DIM), np.empty(ACTION_DIM)
    for a0, g in zip((0, 8), GRIPPER_DIMS, strict=True):
        low[g - 6 : g], high[g - 6 : g] = ctrl_range[a0 : a0 + 6, 0], ctrl_range[a0 : a0 + 6, 1]
        low[g], high[g] = normalize_gripper_position(ctrl_range[a0 + 6])
    return low, high
