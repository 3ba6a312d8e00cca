"""Behaviour of the two ALOHA tasks: initial-state sampling, contact-based reward stages and success, as in
gym-aloha.

Everything here is a pure function of a model/data pair or of a random generator: no module state. The tasks'
static facts live in `lerobot_dagger.envs.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

#: Highest reward stage; reaching it is success.
MAX_REWARD_STAGE = 4

#: The table area (x, y in metres) where the arms can still reach an object, and the lowest z (m) of an object's
#: centre still on the table: an object outside it (pushed off the table or beyond the arms) cannot be recovered.
REACH_X = (-0.3, 0.3)
REACH_Y = (0.25, 0.75)
REACH_MIN_Z = -0.01

LEFT_FINGER = "vx300s_left/10_left_gripper_finger"
RIGHT_FINGER = "vx300s_right/10_right_gripper_finger"


def _contact_pairs(model: mujoco.MjModel, data: mujoco.MjData) -> set[tuple[str, str]]:
    # Ordered (geom1, geom2) name pairs, exactly the test gym-aloha's reward uses.
    con = data.contact
    return {
        (
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g1)),
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g2)),
        )
        for g1, g2 in zip(con.geom1[: data.ncon], con.geom2[: data.ncon], strict=True)
    }


def objects_within_reach(env_state: np.ndarray) -> bool:
    """Whether every object of `env_state` ((7 · n,) object poses x, y, z, qw, qx, qy, qz, as
    `SimState.environment_state`) lies on the table within the arms' reach (`REACH_X`, `REACH_Y`, above
    `REACH_MIN_Z`); the scripted experts cannot recover a state where one does not."""
    poses = np.asarray(env_state, np.float64).reshape(-1, 7)
    x, y, z = poses[:, 0], poses[:, 1], poses[:, 2]
    inside = (REACH_X[0] <= x) & (x <= REACH_X[1]) & (REACH_Y[0] <= y) & (y <= REACH_Y[1]) & (z > REACH_MIN_Z)
    return bool(inside.all())


@dataclass(frozen=True)
class AlohaTask:
    """What a task does in the sim: where its objects start and how far it has got; stateless.

    The task's static facts (name, MJCF file, object-state size, instruction, ...) are its
    `lerobot_dagger.envs.registry.TaskSpec`, which holds one of these as `behaviour`.
    """

    def sample_env_state(self, rng: np.random.RandomState | np.random.Generator) -> np.ndarray:
        """Initial object poses (7 per object: x, y, z, qw, qx, qy, qz) drawn from `rng`."""
        raise NotImplementedError

    def reward_stage(self, model: mujoco.MjModel, data: mujoco.MjData) -> int:
        """Reward stage 0..MAX_REWARD_STAGE of a forward-computed state (MAX_REWARD_STAGE is success)."""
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
