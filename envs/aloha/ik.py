"""Differential inverse kinematics for the two ViperX arms of the ALOHA scenes (damped least squares, numpy).

`BimanualIK` turns end-effector ("tool point") target poses of both arms into 6 joint positions per arm, in the
layout of the env's 14-D action. It is a pure function of its inputs: every call starts from the joint positions
it is given (no warm start carried between calls), so an expert built on it stays Markov.

Frames and units: positions in metres in the world frame, orientations as (3, 3) rotation matrices
(world-from-gripper). The *tool point* is a point fixed in each `gripper_link` body, `TOOL_OFFSET` along its
local x axis (between the fingers, which close along local y); targets are expressed for the tool point and
converted to `gripper_link` targets here.

The problem is the one a mink `FrameTask` per gripper link + weak `PostureTask` + `ConfigurationLimit` QP poses
(same costs, same Levenberg-Marquardt damping, one full step per iteration), solved per arm as a 6x6 linear
system with the joint bounds as a small active set: each arm's 6 joints affect only its own gripper link and
the posture cost is diagonal, so the two arms decouple; errors are world-frame (position difference and
rotation vector), which equals mink's body twist to first order for the few-centimetre targets the experts
send. Much cheaper than the generic QP (no qpsolvers / per-task Python overhead).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.robot import ARM_QPOS, ARMS, N_ARM_QPOS, START_ARM_POSE

#: Tool point in each gripper_link's frame (m): between the fingers, 0.13 m along local x.
TOOL_OFFSET = np.array([0.13, 0.0, 0.0])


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
        such as the transfer-cube left arm's 90° are free; the insertion expert raises it, which helps it keep
        the peg aligned).
    iterations: linear solves per call; each integrates a full step (dt = 1), two are enough for targets a
        few centimetres away.
    damping: Levenberg-Marquardt damping of the QP (regularizes near singularities).
    """

    position_cost: float = 1.0
    orientation_cost: float = 0.3
    posture_cost: float = 1e-3
    roll_posture_cost: float = 3e-2
    wrist_rotate_posture_cost: float | None = None
    iterations: int = 2
    damping: float = 1e-4
    #: Skip the remaining iterations when, at the start of one, every gripper link is already within this
    #: position (m) and rotation (rad) error of its target (one linear step is then exact to ~1e-5 m).
    converged_pos: float = 0.003
    converged_rot: float = 0.01


def so3_log(rot: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) of a rotation matrix; robust near 0 and near π."""
    cos = min(1.0, max(-1.0, 0.5 * (rot[0, 0] + rot[1, 1] + rot[2, 2] - 1.0)))
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if cos > 0.99999:
        return 0.5 * w
    angle = float(np.arccos(cos))
    if cos > -0.999:
        return w * (angle / (2.0 * np.sin(angle)))
    # Near π: the axis from the symmetric part, signed by the skew part.
    # Symmetric part: cos I + (1 - cos) a a'.
    d = np.sqrt(np.maximum((np.diag(rot) - cos) / (1.0 - cos), 0.0))
    i = int(np.argmax(d))
    axis = (rot[i] + rot[:, i]) / (2.0 * (1.0 - cos) * d[i])
    axis[i] = d[i]
    axis /= np.linalg.norm(axis)
    if axis @ w < 0:
        axis = -axis
    return axis * angle


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    angle = float(np.sqrt(w @ w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if angle < 1e-9:
        return np.eye(3) + k
    return np.eye(3) + (np.sin(angle) / angle) * k + ((1.0 - np.cos(angle)) / angle**2) * (k @ k)


class BimanualIK:
    """Differential IK for both arms of one ALOHA task model.

    Args:
        model: the task's `MjModel` (from `scene.load_model`); the IK keeps its own `MjData`, never touching
            the caller's.
        settings: problem weights (`IKSettings`).
        posture: (nq,) qpos that the weak posture task pulls towards (default: the model's qpos0 with the
            arms at the start pose).
        joint_bounds: optional (6, 2) [low, high] bounds (rad) of each arm's 6 joints (same for both arms),
            intersected with the model's joint ranges: the IK never drives a joint outside them (a joint
            already outside may only move back in). The experts use them to keep the IK out of the postures where
            they hand over to their joint-space HOME phase.
    """

    #: Fraction of the distance to a joint bound that one step may cover (mink's ConfigurationLimit gain).
    LIMIT_GAIN = 0.95

    def __init__(
        self,
        model: mujoco.MjModel,
        settings: IKSettings = IKSettings(),
        posture: np.ndarray | None = None,
        joint_bounds: np.ndarray | None = None,
    ):
        self.model = model
        self.settings = settings
        self.data = mujoco.MjData(model)
        if posture is None:
            posture = model.qpos0.copy()
            posture[:N_ARM_QPOS] = START_ARM_POSE
        posture = np.asarray(posture, dtype=np.float64)
        cost = np.full(6, settings.posture_cost)
        cost[3] = settings.roll_posture_cost
        if settings.wrist_rotate_posture_cost is not None:
            cost[5] = settings.wrist_rotate_posture_cost
        self._posture_w = cost**2
        self._task_w = np.r_[np.full(3, settings.position_cost**2), np.full(3, settings.orientation_cost**2)]
        self._body = {arm: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, gripper_body(arm)) for arm in ARMS}
        self._posture = {arm: posture[ARM_QPOS[arm]].copy() for arm in ARMS}
        self._bounds = {}
        for arm in ARMS:
            lo, hi = model.jnt_range[ARM_QPOS[arm], 0].copy(), model.jnt_range[ARM_QPOS[arm], 1].copy()
            if joint_bounds is not None:
                bounds = np.asarray(joint_bounds, dtype=np.float64)
                if bounds.shape != (6, 2):
                    raise ValueError(f"joint_bounds must have shape (6, 2), got {bounds.shape}")
                lo, hi = np.maximum(lo, bounds[:, 0]), np.minimum(hi, bounds[:, 1])
            self._bounds[arm] = (lo, hi)
        # One (6, nv) buffer; mj_jacBody writes its position rows and rotation rows into the two halves.
        self._jac = np.zeros((6, model.nv))
        self._jacp, self._jacr = self._jac[:3], self._jac[3:]
        self._eye = np.eye(6)
        self._conv_pos2, self._conv_rot2 = settings.converged_pos**2, settings.converged_rot**2

    @staticmethod
    def link_target(tool_pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool point pose → `gripper_link` (position, rotation) with the same orientation."""
        rot = np.asarray(rot, dtype=np.float64)
        return np.asarray(tool_pos, dtype=np.float64) - rot @ TOOL_OFFSET, rot

    def solve(self, qpos: np.ndarray, targets: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Joint positions that bring the tool points to their targets.

        Args:
            qpos: (nq,) current generalized positions (the IK starts from them).
            targets: arm name → (tool position (3,), rotation (3, 3)) for each arm in `ARMS`.

        Returns:
            (nq,) qpos after `settings.iterations` damped least-squares steps (one when both links start within
            `converged_pos` / `converged_rot` of their targets); only the arm joints change.
        """
        missing = [arm for arm in ARMS if arm not in targets]
        if missing:
            raise ValueError(f"IK targets missing for arm(s) {missing}; expected keys {ARMS}")
        m, d = self.model, self.data
        q = np.array(qpos, dtype=np.float64)
        links = {arm: self.link_target(*targets[arm]) for arm in ARMS}
        damping = self.settings.damping
        small = True
        for it in range(self.settings.iterations):
            if it > 0 and small:
                break
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for arm in ARMS:
                idx = ARM_QPOS[arm]
                body = self._body[arm]
                pos_t, rot_t = links[arm]
                err = np.empty(6)
                err[:3] = pos_t - d.xpos[body]
                err[3:] = so3_log(rot_t @ d.xmat[body].reshape(3, 3).T)
                small = small and err[:3] @ err[:3] < self._conv_pos2 and err[3:] @ err[3:] < self._conv_rot2
                mujoco.mj_jacBody(m, d, self._jacp, self._jacr, body)
                jac = self._jac[:, idx]
                jw = jac.T * self._task_w
                hess = jw @ jac
                hess.flat[::7] += self._posture_w + damping
                grad = jw @ err - self._posture_w * (q[idx] - self._posture[arm])
                lo, hi = self._bounds[arm]
                # A joint already outside its bounds may not go further out, but is not forced back in (forcing
                # it can jam an arm whose fingers rest on the table); inside, mink's limit rule.
                dlo = np.minimum(self.LIMIT_GAIN * (lo - q[idx]), 0.0)
                dhi = np.maximum(self.LIMIT_GAIN * (hi - q[idx]), 0.0)
                q[idx] += self._box_solve(hess, grad, dlo, dhi)
        return q

    @staticmethod
    def _box_solve(hess: np.ndarray, grad: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """argmin ½ x'Hx - g'x subject to lo <= x <= hi (H positive definite, 6x6), by a few active-set passes."""
        x = np.linalg.solve(hess, grad)
        free = np.ones(6, dtype=bool)
        for _ in range(6):
            viol = free & ((x < lo) | (x > hi))
            if not viol.any():
                break
            free &= ~viol
            x = np.clip(x, lo, hi)
            if free.any():
                fixed = ~free
                rhs = grad[free] - hess[np.ix_(free, fixed)] @ x[fixed]
                x[free] = np.linalg.solve(hess[np.ix_(free, free)], rhs)
        return np.clip(x, lo, hi)

    def tool_pose(self, data: mujoco.MjData, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(tool position (3,), rotation (3, 3)) of `arm` in a forward-computed `data` of the same model."""
        body = self._body[arm]
        rot = data.xmat[body].reshape(3, 3).copy()
        return data.xpos[body] + rot @ TOOL_OFFSET, rot
