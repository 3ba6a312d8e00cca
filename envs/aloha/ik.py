"""Differential inverse kinematics for the two ViperX arms of the ALOHA scenes, on `mink`.

`BimanualIK` turns end-effector ("tool point") target poses of both arms into 6 joint positions per arm, in the
layout of the env's 14-D action. It is a pure function of its inputs: every call starts from the joint positions
it is given (no warm start carried between calls), so an expert built on it stays Markov.

Frames and units: positions in metres in the world frame, orientations as (3, 3) rotation matrices
(world-from-gripper). The *tool point* is a point fixed in each `gripper_link` body, `TOOL_OFFSET` along its
local x axis (the fingers span 0.064-0.154 m along that axis and close along local y, see
/work/shared/docs/sim-facts.md); targets are expressed for the tool point and converted to `gripper_link`
targets here.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.tasks import N_ARM_QPOS

#: Arm names in action order (left arm first).
ARMS = ("left", "right")
#: Tool point in each gripper_link's frame (m): between the fingers, 0.13 m along local x.
TOOL_OFFSET = np.array([0.13, 0.0, 0.0])
#: qpos indices of each arm's 6 joints (the 2 finger slides follow them).
ARM_QPOS = {"left": np.arange(0, 6), "right": np.arange(8, 14)}


def gripper_body(arm: str) -> str:
    return f"vx300s_{arm}/gripper_link"


@dataclass(frozen=True)
class IKSettings:
    """Weights of the IK problem.

    position_cost / orientation_cost: FrameTask costs (per metre / per radian) of both gripper frames.
    posture_cost: weak PostureTask cost (per rad) pulling the arm joints towards the start pose.
    roll_posture_cost: stronger posture cost of the forearm roll joint: forearm roll and wrist rotate are nearly
        redundant for small wrist angles, and with a weak cost the IK drifts into a flipped solution (forearm
        roll -π, wrist rotate +π at its limit) from which it cannot reach yawed targets. Rolls of the gripper
        about its pointing axis go to wrist rotate.
    wrist_rotate_posture_cost: posture cost of wrist rotate (default: the weak `posture_cost`, so that rolls
        such as the transfer-cube left arm's 90° are free; the insertion expert raises it, which measurably
        helps its peg alignment: 35/40 vs 21/30 successes).
    iterations: QP solves per call; each integrates a full step (dt = 1), two are enough for targets a few
        centimetres away (sim-facts: 0.47 ms per label with two).
    damping: Levenberg-Marquardt damping of the QP (regularizes near singularities).
    """

    position_cost: float = 1.0
    orientation_cost: float = 0.3
    posture_cost: float = 1e-3
    roll_posture_cost: float = 3e-2
    wrist_rotate_posture_cost: float | None = None
    iterations: int = 2
    damping: float = 1e-4


class BimanualIK:
    """mink IK for both arms of one ALOHA task model.

    Args:
        model: the task's `MjModel` (from `scene.load_model`); the IK keeps its own copy of the data, never
            touching the caller's.
        settings: problem weights (`IKSettings`).
        posture: (nq,) qpos that the weak posture task pulls towards (default: the model's qpos0 with the
            arms at the start pose).
    """

    def __init__(self, model: mujoco.MjModel, settings: IKSettings = IKSettings(), posture: np.ndarray | None = None):
        self.model = model
        self.settings = settings
        self.configuration = mink.Configuration(model)
        self.frame_tasks = {
            arm: mink.FrameTask(
                frame_name=gripper_body(arm),
                frame_type="body",
                position_cost=settings.position_cost,
                orientation_cost=settings.orientation_cost,
            )
            for arm in ARMS
        }
        cost = np.zeros(model.nv)
        for arm in ARMS:
            # Arm joints precede the objects' free joints: dof index = qpos index.
            cost[ARM_QPOS[arm]] = settings.posture_cost
            cost[ARM_QPOS[arm][3]] = settings.roll_posture_cost
            if settings.wrist_rotate_posture_cost is not None:
                cost[ARM_QPOS[arm][5]] = settings.wrist_rotate_posture_cost
        self.posture_task = mink.PostureTask(model, cost=cost)
        if posture is None:
            from lerobot_dagger.envs.aloha.tasks import START_ARM_POSE

            posture = model.qpos0.copy()
            posture[:N_ARM_QPOS] = START_ARM_POSE
        self.posture_task.set_target(np.asarray(posture, dtype=np.float64))
        self.limits = [mink.ConfigurationLimit(model)]
        self._tasks = [*self.frame_tasks.values(), self.posture_task]

    @staticmethod
    def link_target(tool_pos: np.ndarray, rot: np.ndarray) -> mink.SE3:
        """Tool point pose → `gripper_link` pose (SE3) with the same orientation."""
        rot = np.asarray(rot, dtype=np.float64)
        pos = np.asarray(tool_pos, dtype=np.float64) - rot @ TOOL_OFFSET
        return mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos)

    def solve(self, qpos: np.ndarray, targets: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Joint positions that bring the tool points to their targets.

        Args:
            qpos: (nq,) current generalized positions (the IK starts from them).
            targets: arm name → (tool position (3,), rotation (3, 3)) for each arm in `ARMS`.

        Returns:
            (nq,) qpos after `settings.iterations` damped QP steps; only the arm joints change meaningfully.
        """
        missing = [arm for arm in ARMS if arm not in targets]
        if missing:
            raise ValueError(f"IK targets missing for arm(s) {missing}; expected keys {ARMS}")
        config = self.configuration
        config.update(np.asarray(qpos, dtype=np.float64))
        for arm in ARMS:
            pos, rot = targets[arm]
            self.frame_tasks[arm].set_target(self.link_target(pos, rot))
        for _ in range(self.settings.iterations):
            vel = mink.solve_ik(
                config, self._tasks, 1.0, solver="daqp", damping=self.settings.damping, limits=self.limits
            )
            config.integrate_inplace(vel, 1.0)
        return config.q.copy()

    def tool_pose(self, data: mujoco.MjData, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(tool position (3,), rotation (3, 3)) of `arm` in a forward-computed `data` of the same model."""
        body = data.body(gripper_body(arm))
        rot = body.xmat.reshape(3, 3).copy()
        return body.xpos + rot @ TOOL_OFFSET, rot
