"""The person's side of a teleop session: device commands → end-effector targets → joint targets (the experts' IK).

`HumanArms` keeps one tool-point target pose per arm. On `take_over` both targets become the poses of the
*commanded* joint targets at that moment (forward kinematics of the last executed action, not of the measured
joints), so the first human action equals the last commanded one: no jump at takeover (LeRobot's
`smooth_handover`; users reported arms snapping back without it). Each `step` moves the driven arm's target by
the command and solves `BimanualIK` from the last commanded joints; grippers move by `gripper_step` per step.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.ik import BimanualIK, so3_exp
from lerobot_dagger.envs.aloha.robot import ARM_QPOS, ARMS, START_ARM_POSE
from lerobot_dagger.teleop.controls import Command

#: Indices of each arm's 6 joints and its gripper in the 14-D action.
_ACTION_JOINTS = {"left": np.arange(0, 6), "right": np.arange(7, 13)}
_ACTION_GRIPPER = {"left": 6, "right": 13}


class HumanArms:
    """End-effector teleoperation of both ALOHA arms.

    Args:
        model: the scene's `MjModel` (the IK and forward kinematics use their own `MjData`).
        step_size: metres per control step at full deflection of `Command.move`.
        rotation_step: radians per control step at full deflection of `Command.rotate`.
        gripper_step: normalized opening per control step of a gripper command.
        arm: the arm driven first ("left" / "right").
    """

    def __init__(self, model: mujoco.MjModel, *, step_size: float, rotation_step: float, gripper_step: float,
                 arm: str = ARMS[0]):
        self.ik = BimanualIK(model)
        self.step_size, self.rotation_step, self.gripper_step = step_size, rotation_step, gripper_step
        self._q = model.qpos0.copy()
        self._q[: len(START_ARM_POSE)] = START_ARM_POSE
        self.arm = arm
        self.targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.command = np.zeros(14)

    def switch_arm(self) -> str:
        """Drive the other arm; returns its name."""
        self.arm = ARMS[1 - ARMS.index(self.arm)]
        return self.arm

    def take_over(self, commanded: np.ndarray) -> None:
        """Start from `commanded`, the (14,) action last sent to the scene: targets = its forward kinematics."""
        self.command = np.asarray(commanded, dtype=np.float64).copy()
        self._q = self._qpos(self.command)
        d = self.ik.data
        d.qpos[:] = self._q
        mujoco.mj_kinematics(self.ik.model, d)
        self.targets = {arm: self.ik.tool_pose(d, arm) for arm in ARMS}

    def step(self, cmd: Command) -> np.ndarray:
        """The (14,) action for one control step under `cmd` (after `take_over`).

        Without motion the joint targets stay exactly where they are (the IK's weak posture task would otherwise
        drift them in its null space, a visible jump right at takeover); a gripper moves only when commanded, and
        then within [0, 1].
        """
        action = self.command.copy()
        if np.any(cmd.move) or np.any(cmd.rotate):
            pos, rot = self.targets[self.arm]
            pos = pos + self.step_size * np.asarray(cmd.move, dtype=np.float64)
            if np.any(cmd.rotate):
                rot = so3_exp(self.rotation_step * np.asarray(cmd.rotate, dtype=np.float64)) @ rot
            self.targets[self.arm] = (pos, rot)
            self._q = self.ik.solve(self._q, self.targets)
            for arm in ARMS:
                action[_ACTION_JOINTS[arm]] = self._q[ARM_QPOS[arm]]
        if cmd.gripper:
            g = _ACTION_GRIPPER[self.arm]
            action[g] = float(np.clip(action[g] + self.gripper_step * cmd.gripper, 0.0, 1.0))
        self.command = action
        return action.astype(np.float32)

    def _qpos(self, action: np.ndarray) -> np.ndarray:
        q = self._q.copy()
        for arm in ARMS:
            q[ARM_QPOS[arm]] = action[_ACTION_JOINTS[arm]]
        return q
