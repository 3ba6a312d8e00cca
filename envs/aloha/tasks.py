"""The two ALOHA tasks: initial-state sampling, contact-based reward stages and success, as in gym-aloha.

Everything here is a pure function of a model/data pair or of a random generator: no module state.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# Arm start pose (qpos of both 8-DoF arms: 6 joints + 2 finger slides each), as in gym-aloha / ACT.
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239], dtype=np.float64
)
N_ARM_QPOS = 16

# Puppet gripper finger-slide range used to (un)normalize the 14-D gripper action / state, as in gym-aloha.
GRIPPER_POSITION_OPEN = 0.05800
GRIPPER_POSITION_CLOSE = 0.01844

#: Highest reward stage; reaching it is success.
MAX_REWARD_STAGE = 4

LEFT_FINGER = "vx300s_left/10_left_gripper_finger"
RIGHT_FINGER = "vx300s_right/10_right_gripper_finger"


def normalize_gripper_position(x):
    """Finger slide position (m) → normalized gripper opening (0 closed, 1 open)."""
    return (x - GRIPPER_POSITION_CLOSE) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def unnormalize_gripper_position(x):
    """Normalized gripper opening → finger slide position (m)."""
    return x * (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE) + GRIPPER_POSITION_CLOSE


def normalize_gripper_velocity(x):
    return x / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def _contact_pairs(model: mujoco.MjModel, data: mujoco.MjData) -> set[tuple[str, str]]:
    # Ordered (geom1, geom2) name pairs, exactly the test gym-aloha's reward uses.
    con = data.contact
    return {
        (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g1)), mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g2)))
        for g1, g2 in zip(con.geom1[: data.ncon], con.geom2[: data.ncon], strict=True)
    }


@dataclass(frozen=True)
class AlohaTask:
    """Static description of one task; subclasses implement sampling and reward."""

    name: str
    #: Short instruction, stored as the LeRobot dataset task string.
    instruction: str
    #: Size of the object part of qpos (free joints: 7 per object).
    env_state_dim: int

    def sample_env_state(self, rng: np.random.RandomState | np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def reward_stage(self, model: mujoco.MjModel, data: mujoco.MjData) -> int:
        raise NotImplementedError


class TransferCubeTask(AlohaTask):
    def sample_env_state(self, rng):
        """Cube pose (x, y, z, qw, qx, qy, qz): x∈[0, 0.2], y∈[0.4, 0.6], z=0.05; same draws as gym-aloha."""
        ranges = np.array([[0.0, 0.2], [0.4, 0.6], [0.05, 0.05]])
        position = rng.uniform(ranges[:, 0], ranges[:, 1])
        return np.concatenate([position, [1.0, 0.0, 0.0, 0.0]])

    def reward_stage(self, model, data):
        """0 none, 1 right gripper touches the cube, 2 and it is lifted, 3 left touches it, 4 and it is lifted."""
        pairs = _contact_pairs(model, data)
        touch_left = ("red_box", LEFT_FINGER) in pairs
        touch_right = ("red_box", RIGHT_FINGER) in pairs
        touch_table = ("red_box", "table") in pairs
        stage = 0
        if touch_right:
            stage = 1
        if touch_right and not touch_table:
            stage = 2
        if touch_left:
            stage = 3
        if touch_left and not touch_table:
            stage = 4
        return stage


_SOCKET = ("socket-1", "socket-2", "socket-3", "socket-4")


class InsertionTask(AlohaTask):
    def sample_env_state(self, rng):
        """Peg pose then socket pose (7 + 7); peg x∈[0.1, 0.2], socket x∈[-0.2, -0.1], y∈[0.4, 0.6], as gym-aloha."""
        peg = rng.uniform([0.1, 0.4, 0.05], [0.2, 0.6, 0.05])
        socket = rng.uniform([-0.2, 0.4, 0.05], [-0.1, 0.6, 0.05])
        quat = [1.0, 0.0, 0.0, 0.0]
        return np.concatenate([peg, quat, socket, quat])

    def reward_stage(self, model, data):
        """1 both grippers touch, 2 both objects lifted, 3 peg touches socket in the air, 4 peg touches the pin."""
        pairs = _contact_pairs(model, data)
        touch_right = ("red_peg", RIGHT_FINGER) in pairs
        touch_left = any((s, LEFT_FINGER) in pairs for s in _SOCKET)
        peg_table = ("red_peg", "table") in pairs
        socket_table = any((s, "table") in pairs for s in _SOCKET)
        peg_socket = any(("red_peg", s) in pairs for s in _SOCKET)
        pin = ("red_peg", "pin") in pairs
        stage = 0
        if touch_left and touch_right:
            stage = 1
        if touch_left and touch_right and not peg_table and not socket_table:
            stage = 2
        if peg_socket and not peg_table and not socket_table:
            stage = 3
        if pin:
            stage = 4
        return stage


TASKS: dict[str, AlohaTask] = {
    "transfer_cube": TransferCubeTask("transfer_cube", "Transfer the cube from the right gripper to the left", 7),
    "insertion": InsertionTask("insertion", "Insert the peg into the socket", 14),
}


def get_task(name: str) -> AlohaTask:
    if name not in TASKS:
        import difflib

        hint = difflib.get_close_matches(name, TASKS, n=1)
        extra = f" Did you mean {hint[0]!r}?" if hint else ""
        raise ValueError(f"Unknown task {name!r}; expected one of {sorted(TASKS)}.{extra}")
    return TASKS[name]
