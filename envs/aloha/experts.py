"""Closed-loop, Markov scripted experts for the ALOHA scenes, in the learner's 14-D joint action space.

An expert answers "what should the robot do *here*?" for any simulator state, including states the learner
reached by its own mistakes. Each call:

1. restores the `SimState` into the expert's own `MjData` (mj_setState + mj_forward) and reads the physical
   situation: object poses, tool-point poses, finger openings and velocities, finger/object contacts;
2. infers each arm's phase (`ArmPhase`) from that situation alone (no time index, no memory);
3. computes tool-point targets from the *current* object poses, limits them to a few centimetres from where
   the tools are now, and turns them into joint targets with damped least-squares differential IK (`ik.BimanualIK`);
4. adds gravity feed-forward (the position actuators have no integral action, so a joint target equal to the
   wanted pose would sag by qfrc_bias / kp).

So the action is a function of the state only: the same state reached through two histories gets the same
label, and after a drop, a bad grasp or a detour the expert re-plans from where things are.

Options that make it a stand-in for a human operator (all off by default) act in `act()` only:
`noise_std` (Gaussian action noise, DART-style), `delay_steps` (reaction delay: `act` returns the action for the
state `delay_steps` calls ago; this one deliberately breaks the Markov property, call `reset()` between
episodes; `reset(seed)` also reseeds the noise per episode) and `skill` < 1 (slower moves and a jittered, less precise target). `label()` returns the clean
labels (a DAgger dataset should store those), except that `skill` also slows the clean labels down.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.env import ACTION_DIM, GRIPPER_INDICES, SimState, _STATE_SPEC
from lerobot_dagger.envs.aloha.ik import ARM_QPOS, ARMS, BimanualIK, IKSettings, so3_exp, so3_log
from lerobot_dagger.envs.aloha.scene import load_model
from lerobot_dagger.envs.aloha.tasks import START_ARM_POSE, get_task, normalize_gripper_position

__all__ = ["ArmPhase", "Expert", "ExpertPhase", "InsertionExpert", "TransferCubeExpert", "make_expert"]

# ------------------------------------------------------------------------------------------------ constants
#: Gripper commands (normalized opening); the env clips them to its action space.
OPEN, CLOSED = 1.0, 0.0
#: Finger slide (m) above which the gripper counts as open enough to descend around an object.
SLIDE_OPEN = 0.048
#: Finger slide speed (m/s) below which a closing grip has settled.
SLIDE_SETTLED = 0.02
#: Max tool-point displacement (m) and rotation (rad) commanded per 50 Hz step at skill 1.
#: sim-facts: limiting targets to ~1.5 cm/step avoided the instabilities of full jumps.
MAX_STEP_POS = 0.015
MAX_STEP_ROT = 0.04
#: HOME bounds (rad) of each arm's 6 joints: an arm with a joint outside them (waist turned away, a wound-up
#: roll, shoulder / elbow / wrist angle within 0.05 rad of its limit) goes HOME. The IK itself is bounded
#: HOME_IK_MARGIN inside them, so the task phases never drive an arm into HOME (no HOME <-> IK chatter).
HOME_WAIST = 1.0
HOME_FOREARM_ROLL = 1.6
HOME_WRIST_ROTATE = 2.8
HOME_LIMIT_MARGIN = 0.05
HOME_IK_MARGIN = 0.1
#: An arm with a joint within HOME_PINNED rad of its IK bound while its tool is more than HOME_FAR m from the
#: task's target also goes HOME: the IK has stalled against its bounds (e.g. an arm wound round backwards,
#: shoulder and wrist at their bounds, creeping at millimetres per step).
HOME_PINNED = 0.02
HOME_FAR = 0.1
#: Joint-space step (rad per 50 Hz step) back to the start pose: HOME_STEP, or for joints whose friction
#: outweighs their position gain more (the wrist joints: frictionloss / kp = 0.6-3 rad) that ratio, up to
#: HOME_STEP_MAX (a 0.15 rad command error leaves a wrist angle jammed at its bound).
HOME_STEP = 0.15
HOME_STEP_MAX = 0.6
#: `break_friction`: a joint slower than STALL_VEL (rad/s) with a target further than STALL_TOL (rad) counts as stalled.
STALL_VEL = 0.05
STALL_TOL = 0.005
#: A HOME move, once started, continues (Markov: read from the joint velocity) while the arm moves towards the
#: start pose faster than HOME_MOMENTUM rad/s, with cos > HOME_ALIGN between velocity and the way home, and is
#: still more than HOME_DONE rad (joint-space norm) from it; so a stalled IK posture is left for the start pose
#: rather than re-entered.
HOME_MOMENTUM = 0.8
HOME_ALIGN = 0.9
HOME_DONE = 0.3
#: Tool within this distance (m) of its grasp point: close the gripper.
GRASP_TOL = 0.012
#: Height (m) above the object of the pre-grasp hover pose.
HOVER = 0.08
#: Tool-point target jitter (m) at skill 0; scaled by (1 - skill).
SKILL_JITTER = 0.01
#: Gripper pitch below horizontal for top grasps (rad), as in ACT's scripted policies.
PICK_PITCH = np.deg2rad(60.0)


def grip_slide(width: float) -> float:
    """Finger slide (m) when gripping an object `width` m wide (measured: 4 cm cube 0.042, 4.4 cm socket 0.044)."""
    return 0.021 + 0.53 * width


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


#: Neutral gripper orientations (world-from-gripper): local x (the pointing direction) towards the middle of the
#: table, local y (the closing direction) along ±world y, local z up.
NEUTRAL_ROT = {"left": np.eye(3), "right": _rz(np.pi)}


_FLIP_X = np.diag([1.0, -1.0, -1.0])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal rotation taking unit vector `a` onto unit vector `b` (identity when they are opposite)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c <= -0.999:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D vector: the same float as np.linalg.norm, without its per-call overhead (~3 us,
    a few dozen calls per label)."""
    return math.sqrt(float(v @ v))


def _wrap(a: float, period: float) -> float:
    """Wrap angle `a` into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


def _yaw_about_up(rot: np.ndarray, period: float) -> float:
    """Yaw (rad) of an object's horizontal axes, modulo its symmetry `period`, whichever of its axes is up."""
    up = int(np.argmax(np.abs(rot[2])))
    horizontal = rot[:, (up + 1) % 3]
    return _wrap(float(np.arctan2(horizontal[1], horizontal[0])), period)


def _limit_pose(
    cur_pos: np.ndarray, cur_rot: np.ndarray, pos: np.ndarray, rot: np.ndarray, max_pos: float, max_rot: float
) -> tuple[np.ndarray, np.ndarray]:
    """Move from the current tool pose towards the target by at most (max_pos m, max_rot rad)."""
    delta = pos - cur_pos
    dist = _norm(delta)
    if dist > max_pos:
        pos = cur_pos + delta * (max_pos / dist)
    err = so3_log(cur_rot.T @ rot)
    ang = _norm(err)
    if ang > max_rot:
        rot = cur_rot @ so3_exp(err * (max_rot / ang))
    return pos, rot


class ArmPhase(enum.IntEnum):
    """What one arm is doing, inferred from the physical state (see each expert's `_plan`).

    IDLE: waits at a neutral pose (nothing to do yet).
    REACH: moves to a hover pose above its object, gripper open.
    DESCEND: moves straight down onto the grasp point (aligned above it, gripper open).
    CLOSE: closes the gripper on the object (tool at the grasp point, or fingers already on it).
    CARRY: carries the held object to its meeting pose.
    HOLD: keeps the held object at its meeting pose (transfer: right arm while the left grasps;
        insertion: left arm holding the socket, right arm with the peg in).
    APPROACH: moves to a stand-off pose in line with the target (transfer: left arm beside the held cube;
        insertion: right arm with the peg in line with the socket's opening).
    ENGAGE: moves straight in along that line (left fingers around the cube; peg into the socket).
    RELEASE: opens the gripper (transfer: right arm once the left arm holds the cube).
    RETREAT: moves the open gripper away from the object.
    HOME: the arm is far from any posture the task needs (waist turned away, a joint at its limit, wound-up
        rolls; e.g. after random joint targets) where differential IK would stall: it moves back towards the
        start pose in joint space, then the task phases take over again.
    """

    IDLE = 0
    REACH = 1
    DESCEND = 2
    CLOSE = 3
    CARRY = 4
    HOLD = 5
    APPROACH = 6
    ENGAGE = 7
    RELEASE = 8
    RETREAT = 9
    HOME = 10


class ExpertPhase(NamedTuple):
    """Phase of both arms."""

    left: ArmPhase
    right: ArmPhase


@dataclass
class _Plan:
    """One arm's decision: phase, tool-point target (world, m / rotation matrix) and gripper command."""

    phase: ArmPhase
    pos: np.ndarray
    rot: np.ndarray
    gripper: float
    #: (6,) joint targets that bypass the IK (HOME only).
    joints: np.ndarray | None = None


class Expert:
    """Base class: state restore and validation, IK, action assembly, operator options.

    Subclasses implement `_plan(readings) -> dict[arm, _Plan]` from the physical readings of the state.

    Args:
        task: task name of the states this expert labels.
        noise_std: σ of Gaussian noise added by `act` to every action dimension (rad for joints, normalized
            opening for grippers); 0 disables it.
        delay_steps: `act` returns the action of the state seen that many calls earlier (0: none).
        skill: in (0, 1]; scales the commanded speed and adds tool-target jitter of (1 - skill) * 1 cm in `act`.
        seed: seed of the `np.random.Generator` that draws noise and jitter.
        break_friction: where a shoulder / elbow joint is at rest (|qvel| < STALL_VEL) and its target differs from
            its position by more than STALL_TOL but less than its friction dead band (frictionloss / kp,
            0.04-0.075 rad), command a full dead band towards the target. Off: the label is the small step from the
            current pose, which a friction-stalled arm does not follow, so DAgger labels taken at a learner's
            stalled states teach the stall. Still a pure function of the state (qvel is part of it).
    """

    task_name: str = ""
    IK_SETTINGS = IKSettings()

    def __init__(
        self, *, noise_std: float = 0.0, delay_steps: int = 0, skill: float = 1.0, seed: int | None = None,
        break_friction: bool = False,
    ):
        if not (np.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be a finite value >= 0, got {noise_std!r}")
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
            raise ValueError(f"delay_steps must be an integer >= 0, got {delay_steps!r}")
        if not (np.isfinite(skill) and 0.0 < skill <= 1.0):
            raise ValueError(f"skill must be in (0, 1], got {skill!r}")
        self.noise_std = float(noise_std)
        self.delay_steps = int(delay_steps)
        self.skill = float(skill)
        self.seed = seed
        self.break_friction = bool(break_friction)
        self.rng = np.random.default_rng(seed)
        self.task = get_task(self.task_name)
        self.model = load_model(self.task_name)
        self.data = mujoco.MjData(self.model)
        self._home_bounds = self._home_joint_bounds()
        self._ik_bounds = self._home_bounds + np.array([HOME_IK_MARGIN, -HOME_IK_MARGIN])
        self.ik = BimanualIK(self.model, self.IK_SETTINGS, joint_bounds=self._ik_bounds)
        self._state_size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        # The arm joints precede the objects' free joints, so their dof indices equal their qpos indices.
        self._arm_dof = {arm: np.array([self.model.jnt_dofadr[j] for j in ARM_QPOS[arm]]) for arm in ARMS}
        # Position actuator gains of the 6 arm joints (biasprm[1] = -kp), for gravity feed-forward.
        self._kp = {"left": self.model.actuator_gainprm[0:6, 0].copy(), "right": self.model.actuator_gainprm[8:14, 0].copy()}
        # Friction dead band (rad) of each arm joint, frictionloss / kp: a position error below it moves nothing.
        self._dead_band = {arm: self.model.dof_frictionloss[self._arm_dof[arm]] / self._kp[arm] for arm in ARMS}
        self._home_step = np.clip(self._dead_band["left"], HOME_STEP, HOME_STEP_MAX)
        self._finger_geoms = {
            arm: tuple(
                mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"vx300s_{arm}/10_{side}_gripper_finger")
                for side in ("left", "right")
            )
            for arm in ARMS
        }
        self._table_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "table")
        low, high = self._action_bounds()
        self.action_low, self.action_high = low, high
        self._queue: deque[np.ndarray] = deque()
        self._contacts: dict[int, set[int]] = {}

    # ------------------------------------------------------------------------------------------- public API
    def act(self, state: SimState) -> np.ndarray:
        """The operator's action (14,) for `state`, with this expert's noise, jitter and delay.

        With the default options it equals `label([state])[0]` and is a pure function of `state`.
        """
        jitter = SKILL_JITTER * (1.0 - self.skill)
        action = self._action(state, jitter=jitter)
        if self.noise_std > 0:
            action = action + self.rng.normal(0.0, self.noise_std, size=ACTION_DIM)
        action = np.clip(action, self.action_low, self.action_high)
        if self.delay_steps == 0:
            return action
        self._queue.append(action)
        while len(self._queue) > self.delay_steps + 1:
            self._queue.popleft()
        # Until `delay_steps` actions are buffered, keep returning the oldest one (the operator has not reacted).
        return self._queue[0].copy()

    def label(self, states: Sequence[SimState]) -> np.ndarray:
        """Clean expert labels (N, 14) for N states: no noise, jitter or delay; float64, inside the action space."""
        if isinstance(states, SimState):
            raise TypeError("label() expects a sequence of SimState; use act(state) for a single state")
        states = list(states)
        out = np.empty((len(states), ACTION_DIM))
        for i, state in enumerate(states):
            out[i] = np.clip(self._action(state, jitter=0.0), self.action_low, self.action_high)
        return out

    def phase(self, state: SimState) -> ExpertPhase:
        """Both arms' phases in `state` (for gating and visualisation)."""
        self._restore(state)
        plans = self._plans(self._read(state))
        return ExpertPhase(plans["left"].phase, plans["right"].phase)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget the delay buffer; with `seed`, also restart the noise / jitter generator
        as `np.random.default_rng(seed)` (and remember it as `self.seed`), so an episode's noisy actions
        depend only on its seed and its states. Without `seed` the generator carries on where it was.
        """
        self._queue.clear()
        if seed is not None:
            self.seed = seed
            self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------------------------------- internals
    def _action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        # Same limits as AlohaEnv.action_space (as float64): arm joints from ctrlrange, grippers normalized.
        cr = self.model.actuator_ctrlrange
        low, high = np.empty(ACTION_DIM), np.empty(ACTION_DIM)
        for arm, (a0, g) in enumerate(((0, 6), (8, 13))):
            low[7 * arm : 7 * arm + 6], high[7 * arm : 7 * arm + 6] = cr[a0 : a0 + 6, 0], cr[a0 : a0 + 6, 1]
            low[g], high[g] = normalize_gripper_position(cr[a0 + 6])
        # float32 rounding of the env's Box could put a float64 bound just outside it: stay strictly inside.
        return np.nextafter(low.astype(np.float32), np.inf).astype(np.float64), np.nextafter(
            high.astype(np.float32), -np.inf
        ).astype(np.float64)

    def _restore(self, state: SimState) -> None:
        if not isinstance(state, SimState):
            raise TypeError(f"Expert expects a SimState from env.unwrapped.get_state(), got {type(state).__name__}")
        if state.task != self.task_name:
            raise ValueError(f"State is of task {state.task!r}, but this expert labels {self.task_name!r}")
        physics = np.asarray(state.physics)
        if physics.shape != (self._state_size,):
            raise ValueError(
                f"State physics vector has shape {physics.shape}, expected ({self._state_size},) for {self.task_name!r}"
            )
        if not np.all(np.isfinite(physics)):
            raise ValueError("State physics vector has non-finite values")
        mujoco.mj_setState(self.model, self.data, physics, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._read_contacts()

    def _touching(self, geom_a: int, geoms_b: frozenset[int]) -> bool:
        """Whether geom `geom_a` touches any of `geoms_b` (from the contact list read once per restored state)."""
        partners = self._contacts.get(geom_a)
        return partners is not None and not partners.isdisjoint(geoms_b)

    def _read_contacts(self) -> None:
        d = self.data
        contacts: dict[int, set[int]] = {}
        for a, b in zip(d.contact.geom1[: d.ncon].tolist(), d.contact.geom2[: d.ncon].tolist(), strict=True):
            contacts.setdefault(a, set()).add(b)
            contacts.setdefault(b, set()).add(a)
        self._contacts = contacts

    def _arm_readings(self, arm: str, object_geoms: frozenset[int]) -> dict:
        """Tool pose, finger slide / speed, and contacts of one arm with one object's geoms."""
        pos, rot = self.ik.tool_pose(self.data, arm)
        slide_idx = ARM_QPOS[arm][-1] + 1
        touches = [self._touching(g, object_geoms) for g in self._finger_geoms[arm]]
        table = frozenset([self._table_geom])
        return {
            "pos": pos,
            "rot": rot,
            "slide": float(self.data.qpos[slide_idx]),
            "slide_vel": float(self.data.qvel[slide_idx]),
            "touch_any": any(touches),
            "grasp": all(touches),
            "on_table": any(self._touching(g, table) for g in self._finger_geoms[arm]),
        }

    def _read(self, state: SimState) -> dict:
        raise NotImplementedError

    def _plan(self, r: dict) -> dict[str, _Plan]:
        raise NotImplementedError

    def _action(self, state: SimState, *, jitter: float) -> np.ndarray:
        self._restore(state)
        readings = self._read(state)
        plans = self._plans(readings)
        max_pos, max_rot = MAX_STEP_POS * self.skill, MAX_STEP_ROT * self.skill
        targets = {}
        for arm in ARMS:
            plan, cur = plans[arm], readings[arm]
            pos = plan.pos
            if jitter > 0:
                pos = pos + self.rng.normal(0.0, jitter, size=3)
            rot = self._unwound(arm, cur["rot"], plan)
            targets[arm] = _limit_pose(cur["pos"], cur["rot"], pos, rot, max_pos, max_rot)
        q = self.ik.solve(self.data.qpos, targets)
        action = np.empty(ACTION_DIM)
        for i, arm in enumerate(ARMS):
            # Gravity feed-forward: a position actuator holds q only if ctrl = q + qfrc_bias / kp.
            bias = self.data.qfrc_bias[self._arm_dof[arm]]
            joints = q[ARM_QPOS[arm]] if plans[arm].joints is None else plans[arm].joints
            if self.break_friction and plans[arm].joints is None:
                joints = self._break_friction(arm, joints)
            action[7 * i : 7 * i + 6] = joints + bias / self._kp[arm]
            action[GRIPPER_INDICES[i]] = plans[arm].gripper
        return action

    def _break_friction(self, arm: str, joints: np.ndarray) -> np.ndarray:
        """(6,) joint targets with the resting shoulder / elbow joints pushed a full dead band (see `break_friction`)."""
        cur = self.data.qpos[ARM_QPOS[arm][:3]]
        vel = self.data.qvel[self._arm_dof[arm][:3]]
        dead = self._dead_band[arm][:3]
        step = joints[:3] - cur
        stalled = (np.abs(vel) < STALL_VEL) & (np.abs(step) > STALL_TOL) & (np.abs(step) < dead)
        out = joints.copy()
        out[:3] = np.where(stalled, cur + np.sign(step) * dead, joints[:3])
        return out

    def _unwound(self, arm: str, cur_rot: np.ndarray, plan: _Plan) -> np.ndarray:
        """The plan's rotation, or that rotation rolled by π about the gripper's pointing axis (the two fingers
        are alike) when the wrist cannot turn to the plan's own without leaving its IK bounds but can to the
        rolled one. Only for an open gripper that holds nothing (a held object would turn with it).

        Wrist rotate turns the gripper about its local x; a wound-up wrist whose shortest turn to the target
        would cross its limit stalls there, while the rolled target is reachable.
        """
        rot = plan.rot
        if plan.gripper != OPEN or plan.phase in (ArmPhase.RELEASE, ArmPhase.HOME):
            return rot
        rel = cur_rot.T @ rot
        roll = float(np.arctan2(rel[2, 1], rel[1, 1]))  # turn about local x still to go (approximately)
        q5 = float(self.data.qpos[ARM_QPOS[arm][5]])
        bound = HOME_WRIST_ROTATE - HOME_IK_MARGIN
        if abs(q5 + roll) <= bound:
            return rot
        flipped = roll - np.pi if roll > 0 else roll + np.pi
        return rot @ _FLIP_X if abs(q5 + flipped) < abs(q5 + roll) else rot

    def _home_joint_bounds(self) -> np.ndarray:
        """(6, 2) HOME bounds of an arm's joints (see HOME_WAIST etc.)."""
        rng = self.model.jnt_range[ARM_QPOS["left"]]
        bounds = rng + np.array([HOME_LIMIT_MARGIN, -HOME_LIMIT_MARGIN])
        for j, lim in ((0, HOME_WAIST), (3, HOME_FOREARM_ROLL), (5, HOME_WRIST_ROTATE)):
            bounds[j] = (-lim, lim)
        return bounds

    def _needs_home(self, arm: str) -> bool:
        qa = self.data.qpos[ARM_QPOS[arm]]
        lo, hi = self._home_bounds[:, 0], self._home_bounds[:, 1]
        if np.any((qa < lo) | (qa > hi)):
            return True
        way = START_ARM_POSE[ARM_QPOS[arm]] - qa
        dist = _norm(way)
        if dist < HOME_DONE:
            return False
        v = self.data.qvel[self._arm_dof[arm]]
        vnorm = _norm(v)
        speed = float(v @ way) / dist
        return speed > HOME_MOMENTUM and speed > HOME_ALIGN * vnorm

    def _ik_stalled(self, arm: str, tool_pos: np.ndarray, target: np.ndarray) -> bool:
        """Whether `arm` has a joint pinned at its IK bound while its tool is far from `target` (HOME_PINNED)."""
        if _norm(target - tool_pos) < HOME_FAR:
            return False
        qa = self.data.qpos[ARM_QPOS[arm]]
        lo, hi = self._ik_bounds[:, 0], self._ik_bounds[:, 1]
        return bool(np.any((qa < lo + HOME_PINNED) | (qa > hi - HOME_PINNED)))

    def _plans(self, r: dict) -> dict[str, _Plan]:
        """The task's plans, with HOME overriding an arm whose joints are far out of the task's postures."""
        plans = self._plan(r)
        for arm in ARMS:
            plan, tool = plans[arm], r[arm]
            if tool["on_table"] and plan.phase in (ArmPhase.IDLE, ArmPhase.APPROACH, ArmPhase.RETREAT):
                # Fingers on the table on the way somewhere else (e.g. left there by a bad policy): the IK's
                # first-order step can press them on; lift straight up first.
                plans[arm] = _Plan(plan.phase, tool["pos"] + np.array([0.0, 0.0, 0.03]), tool["rot"], plan.gripper)
            if self._needs_home(arm) or self._ik_stalled(arm, tool["pos"], plans[arm].pos):
                qa = self.data.qpos[ARM_QPOS[arm]]
                way = START_ARM_POSE[ARM_QPOS[arm]] - qa
                # Each joint steps by up to its HOME step: a full step per joint (rather than one straight
                # joint-space line) keeps every joint's command error large enough to break its friction (a
                # folded elbow at its limit stays jammed otherwise).
                limit = self._home_step * self.skill
                step = np.clip(way, -limit, limit)
                # The gripper does what the task phase says: an arm holding its object keeps it on the way home.
                plans[arm] = _Plan(ArmPhase.HOME, r[arm]["pos"], r[arm]["rot"], plans[arm].gripper, joints=qa + step)
        return plans

    # -------------------------------------------------------------------------------------- shared pieces
    def _pick_plan(
        self, arm: str, tool: dict, grasp_pos: np.ndarray, rot: np.ndarray, width: float, hover: float = HOVER
    ) -> _Plan:
        """Top grasp of a free object at `grasp_pos` with orientation `rot`: reach, descend, close.

        `width` (m) is the object's width between the fingers: a closing gripper whose slide has gone below
        the slide of that width (minus a margin) has missed, and opens again.
        Markov rules: close when the tool is within GRASP_TOL of the grasp point and the fingers are not closed
        past the object's width (or both fingers already touch the object); descend when the (open) tool is above the grasp point within 1 cm horizontally; otherwise
        reach the hover pose, rising first when low so as not to sweep the object.
        """
        offset = tool["pos"] - grasp_pos
        horizontal = _norm(offset[:2])
        if tool["grasp"]:
            return _Plan(ArmPhase.CLOSE, grasp_pos, rot, CLOSED)
        if tool["on_table"]:
            # Fingers stuck on the table (they cannot close there): lift straight up, open.
            return _Plan(ArmPhase.REACH, tool["pos"] + np.array([0.0, 0.0, 0.03]), rot, OPEN)
        if _norm(offset) < GRASP_TOL and tool["slide"] > grip_slide(width) - 0.004:
            return _Plan(ArmPhase.CLOSE, grasp_pos, rot, CLOSED)
        hover_pos = grasp_pos + np.array([0.0, 0.0, hover])
        if horizontal < 0.01 and -0.005 < offset[2] < hover + 0.02 and tool["slide"] > SLIDE_OPEN:
            return _Plan(ArmPhase.DESCEND, grasp_pos, rot, OPEN)
        if offset[2] < 0.6 * hover and horizontal > 0.01:
            # Low and off to the side (e.g. after a missed grasp): go up first.
            up = np.array([tool["pos"][0], tool["pos"][1], grasp_pos[2] + hover])
            return _Plan(ArmPhase.REACH, up, rot, OPEN)
        return _Plan(ArmPhase.REACH, hover_pos, rot, OPEN)

    @staticmethod
    def _holds(tool: dict, obj_pos: np.ndarray, width: float, on_table: bool) -> bool:
        """Whether an arm holds an object `width` m wide whose centre is at `obj_pos`.

        Both fingers touching it, or the fingers closed to the object's width with the object between them
        (fingertip grips of the thin peg lose both contacts for a step now and then while the peg stays put;
        reopening then would drop it); and the grip has settled or already carries the object off the table.
        """
        local = tool["rot"].T @ (obj_pos - tool["pos"])  # object centre in the gripper frame, from the tool point
        between = -0.05 < local[0] < 0.04 and abs(local[1]) < 0.006 and abs(local[2]) < 0.03
        closed_on_it = abs(tool["slide"] - grip_slide(width)) < 0.004
        held = tool["grasp"] or (closed_on_it and (tool["touch_any"] or between))
        return held and (abs(tool["slide_vel"]) < SLIDE_SETTLED or not on_table)

    @staticmethod
    def _shift_plan(phase: ArmPhase, tool: dict, obj_pos: np.ndarray, obj_goal: np.ndarray, rot, gripper) -> _Plan:
        """Move a held object to `obj_goal` by moving the tool by (goal - object)."""
        return _Plan(phase, tool["pos"] + (obj_goal - obj_pos), rot, gripper)


# ================================================================================================ transfer
class TransferCubeExpert(Expert):
    """Right arm picks the cube and brings it to the meeting point; left arm takes it; right arm lets go.

    Phases (right arm / left arm):
        cube free → right REACH / DESCEND / CLOSE, left IDLE;
        right holds it away from the meeting point → right CARRY, left IDLE (waits in its stand-off pose);
        right holds it at the meeting point → right HOLD, left APPROACH / ENGAGE / CLOSE;
        left holds it → right RELEASE then RETREAT, left HOLD (keeps the cube at the meeting point).
    """

    task_name = "transfer_cube"
    #: Where the cube is handed over (world, m), as ACT's scripted policy.
    MEET = np.array([0.0, 0.5, 0.25])
    #: Cube within this distance (m) of MEET counts as presented to the left arm.
    MEET_TOL = 0.04
    #: Left tool stand-off from the cube along -x (m) before moving in.
    STANDOFF = 0.10
    #: Left tool lateral error (m) within which it moves in on the cube, and most lateral target lead (m).
    LATERAL_TOL = 0.015
    LEAD = 0.01
    #: Right tool grasp point relative to the cube centre (m): slightly high so fingertips clear the table.
    GRASP_DZ = 0.005
    PICK_ROT = NEUTRAL_ROT["right"] @ _ry(PICK_PITCH)
    #: Left arm rolled 90° about its pointing axis: fingers close along world z, on the cube's top/bottom.
    LEFT_ROT = NEUTRAL_ROT["left"] @ _rx(np.pi / 2)

    def __init__(self, **options):
        super().__init__(**options)
        self._box_geoms = frozenset([mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "red_box")])
        self._box_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "box")

    def _read(self, state):
        d = self.data
        box_id = next(iter(self._box_geoms))
        return {
            "box_pos": d.geom_xpos[box_id].copy(),
            "box_rot": d.geom_xmat[box_id].reshape(3, 3).copy(),
            "box_on_table": self._touching(self._table_geom, self._box_geoms),
            "left": self._arm_readings("left", self._box_geoms),
            "right": self._arm_readings("right", self._box_geoms),
        }

    def _plan(self, r):
        box, left, right = r["box_pos"], r["left"], r["right"]
        left_wait = _Plan(ArmPhase.IDLE, self.MEET - np.array([self.STANDOFF, 0, 0]), self.LEFT_ROT, OPEN)
        right_rest = self.MEET + np.array([0.12, 0.0, 0.03])

        if self._holds(left, box, 0.04, on_table=True):
            # Handover done on the left side: left keeps the cube at the meeting point, right lets go and leaves.
            l_plan = self._shift_plan(ArmPhase.HOLD, left, box, self.MEET, self.LEFT_ROT, CLOSED)
            if right["touch_any"] and right["slide"] < SLIDE_OPEN:
                r_plan = _Plan(ArmPhase.RELEASE, right["pos"], right["rot"], OPEN)
            else:
                r_plan = _Plan(ArmPhase.RETREAT, right_rest, self.PICK_ROT, OPEN)
            return {"left": l_plan, "right": r_plan}

        right_holds = self._holds(right, box, 0.04, r["box_on_table"])
        if right_holds:
            if _norm(box - self.MEET) > self.MEET_TOL:
                r_plan = self._shift_plan(ArmPhase.CARRY, right, box, self.MEET, self.PICK_ROT, CLOSED)
                return {"left": left_wait, "right": r_plan}
            r_plan = self._shift_plan(ArmPhase.HOLD, right, box, self.MEET, self.PICK_ROT, CLOSED)
            return {"left": self._left_take(left, box), "right": r_plan}

        if right["grasp"]:  # fingers on the cube, still closing
            return {"left": left_wait, "right": _Plan(ArmPhase.CLOSE, right["pos"], right["rot"], CLOSED)}

        # Cube free (on the table, dropped, or pushed): the right arm (re-)grasps it where it is, yaw-aligned.
        yaw = _yaw_about_up(r["box_rot"], np.pi / 2)
        rot = _rz(yaw) @ self.PICK_ROT
        grasp = box + np.array([0.0, 0.0, self.GRASP_DZ])
        r_plan = self._pick_plan("right", right, grasp, rot, width=0.04)
        if left["touch_any"]:
            # The left arm is in the way of a free cube (e.g. a failed handover): open and back off.
            return {"left": _Plan(ArmPhase.RETREAT, left_wait.pos, self.LEFT_ROT, OPEN), "right": r_plan}
        return {"left": left_wait, "right": r_plan}

    def _left_take(self, left: dict, box: np.ndarray) -> _Plan:
        """Left arm takes the cube presented at the meeting point: stand-off, move in along +x, close.

        The joints' friction (frictionloss up to 60 N m against position gains of 800-1600 N m/rad) can leave
        the tool a centimetre off a target it is already close to; so the lateral (y, z) part of the target
        leads the cube by the remaining lateral error (up to LEAD cm), and moving in is allowed from LATERAL_TOL.
        """
        offset = left["pos"] - box
        lateral = _norm(offset[1:])
        lead = np.zeros(3)
        lead[1:] = -offset[1:] * min(1.0, self.LEAD / max(lateral, 1e-9))
        if left["grasp"] or (_norm(offset) < GRASP_TOL and left["slide"] > grip_slide(0.04) - 0.004):
            return _Plan(ArmPhase.CLOSE, box, self.LEFT_ROT, CLOSED)
        if lateral < self.LATERAL_TOL and -self.STANDOFF - 0.02 < offset[0] < 0.01 and left["slide"] > SLIDE_OPEN:
            return _Plan(ArmPhase.ENGAGE, box + lead, self.LEFT_ROT, OPEN)
        return _Plan(ArmPhase.APPROACH, box - np.array([self.STANDOFF, 0, 0]) + lead, self.LEFT_ROT, OPEN)


# ================================================================================================ insertion
class InsertionExpert(Expert):
    """Left arm picks the socket, right arm the peg; both lift; the right arm inserts the peg into the socket.

    Phases: each arm REACH / DESCEND / CLOSE on its object, then CARRY to its meeting pose. The left arm then
    HOLDs the socket there. Once the socket is held in the air, the right arm APPROACHes a stand-off pose with
    the peg in line with the socket's axis (aligning position and axis from the current poses of both), then
    ENGAGEs along that axis until the peg touches the pin, and HOLDs.
    """

    task_name = "insertion"
    IK_SETTINGS = IKSettings(wrist_rotate_posture_cost=3e-2)
    #: Socket centre held by the left arm (world, m).
    SOCKET_GOAL = np.array([-0.05, 0.5, 0.2])
    #: Peg centre while waiting for the socket (world, m).
    PEG_WAIT = np.array([0.15, 0.5, 0.2])
    #: Peg centre offsets along the socket's axis (m): stand-off, and fully in (the peg's end reaches the pin
    #: face at 0.10: 0.04 pin half-length + 0.06 peg half-length).
    STANDOFF = 0.17
    INSERTED = 0.085
    #: Lateral peg-socket alignment (m) needed to move in.
    ALIGN_TOL = 0.004
    #: Lateral error (m) within which a peg already moving in keeps going (clearance in the socket: 8 mm).
    CONTINUE_TOL = 0.0065
    #: Fraction of the peg's remaining misalignment the gripper's orientation target corrects per step. The
    #: fingertip grip lets the peg swing a little about the fingers; correcting all of it at once (1.0) chased
    #: that swing, which grew until the peg slipped out (measured: 16 of 18 insertion recovery failures over
    #: 200 seeds, peg re-picked and dropped again on the way in); 0.3 damps it (15 of those 18 then succeed).
    ALIGN_GAIN = 0.3
    #: Grasp points along each object's axis (m) from its centre, towards the arm holding it, and heights.
    GRASP_ALONG = 0.02
    GRASP_DZ = 0.012
    MIN_GRASP_Z = 0.026
    #: Socket from the side at ACT's 60° pitch; the thin, low peg straight from above (at 60° the pitched
    #: fingertips hit the table before they reach around the 2 cm peg, and the grip slips when lifting).
    PICK_ROT = {"left": NEUTRAL_ROT["left"] @ _ry(PICK_PITCH), "right": NEUTRAL_ROT["right"] @ _ry(np.pi / 2)}

    def __init__(self, **options):
        super().__init__(**options)
        gid = lambda name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self._peg_geoms = frozenset([gid("red_peg")])
        self._socket_geoms = frozenset([gid(f"socket-{i}") for i in range(1, 5)] + [gid("pin")])
        self._peg_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "peg")
        self._socket_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "socket")

    def _read(self, state):
        d = self.data
        return {
            "peg_pos": d.xpos[self._peg_body].copy(),
            "peg_rot": d.xmat[self._peg_body].reshape(3, 3).copy(),
            "socket_pos": d.xpos[self._socket_body].copy(),
            "socket_rot": d.xmat[self._socket_body].reshape(3, 3).copy(),
            "peg_on_table": self._touching(self._table_geom, self._peg_geoms),
            "socket_on_table": self._touching(self._table_geom, self._socket_geoms),
            "left": self._arm_readings("left", self._socket_geoms),
            "right": self._arm_readings("right", self._peg_geoms),
        }

    @staticmethod
    def _axis_towards(rot: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The object's long (local x) axis, signed to point along `direction`."""
        axis = rot[:, 0]
        return axis if axis @ direction >= 0 else -axis

    def _pick(self, arm, tool, obj_pos, obj_rot, towards_x, width):
        axis = self._axis_towards(obj_rot, np.array([towards_x, 0.0, 0.0]))
        # The long axis lies horizontal when the object rests on the table; yaw the gripper to be square to it.
        yaw = _wrap(float(np.arctan2(axis[1], axis[0])) - (0.0 if towards_x > 0 else np.pi), 2 * np.pi)
        rot = _rz(yaw) @ self.PICK_ROT[arm]
        grasp = obj_pos + self.GRASP_ALONG * axis
        # The pitched fingertips reach ~2 cm below the tool point: keep them off the table for the low peg.
        grasp[2] = max(grasp[2] + self.GRASP_DZ, self.MIN_GRASP_Z)
        return self._pick_plan(arm, tool, grasp, rot, width)

    def _plan(self, r):
        left, right = r["left"], r["right"]
        peg, socket = r["peg_pos"], r["socket_pos"]

        # ---- left arm: socket
        left_holds = self._holds(left, socket, 0.044, r["socket_on_table"])
        if left_holds:
            near = _norm(socket - self.SOCKET_GOAL) < 0.03
            phase = ArmPhase.HOLD if near else ArmPhase.CARRY
            # Keep the socket's axis level and along x, whatever it slipped to in the grip (a tilted socket
            # asks the peg arm for an orientation its friction-bound wrist reaches only slowly): rotate the
            # gripper by the rotation taking the socket's axis onto +x, about the socket centre.
            s_axis = self._axis_towards(r["socket_rot"], np.array([1.0, 0.0, 0.0]))
            level = _rotation_between(s_axis, np.array([1.0, 0.0, 0.0]))
            tool_goal = self.SOCKET_GOAL + level @ (left["pos"] - socket)
            l_plan = _Plan(phase, tool_goal, level @ left["rot"], CLOSED)
        elif left["grasp"]:
            l_plan = _Plan(ArmPhase.CLOSE, left["pos"], left["rot"], CLOSED)
        else:
            l_plan = self._pick("left", left, socket, r["socket_rot"], towards_x=-1.0, width=0.044)
        # Present the peg only to a socket held still at its goal (aligning to a moving socket shakes the peg).
        socket_ready = left_holds and not r["socket_on_table"] and _norm(socket - self.SOCKET_GOAL) < 0.03

        # ---- right arm: peg
        right_holds = self._holds(right, peg, 0.02, r["peg_on_table"])
        if not right_holds:
            if right["grasp"]:
                r_plan = _Plan(ArmPhase.CLOSE, right["pos"], right["rot"], CLOSED)
            else:
                r_plan = self._pick("right", right, peg, r["peg_rot"], towards_x=1.0, width=0.02)
            return {"left": l_plan, "right": r_plan}
        if not socket_ready:
            r_plan = self._shift_plan(ArmPhase.CARRY, right, peg, self.PEG_WAIT, self.PICK_ROT["right"], CLOSED)
            return {"left": l_plan, "right": r_plan}
        return {"left": l_plan, "right": self._insert(r, right)}

    def _insert(self, r, right) -> _Plan:
        """Align the held peg with the socket's axis (a damped correction, see ALIGN_GAIN), then push it in along
        that axis (rigid grasp assumed)."""
        peg, socket = r["peg_pos"], r["socket_pos"]
        s_axis = self._axis_towards(r["socket_rot"], peg - socket)  # socket axis, pointing out towards the peg
        p_axis = self._axis_towards(r["peg_rot"], -s_axis)  # peg axis, pointing into the socket
        # Rotation taking the peg's axis onto -s_axis (the minimal one), applied about the peg centre.
        v = np.cross(p_axis, -s_axis)
        c = float(p_axis @ -s_axis)
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        align = np.eye(3) + vx + vx @ vx / (1.0 + c) if c > -0.999 else np.eye(3)
        align = so3_exp(self.ALIGN_GAIN * so3_log(align))
        rel = peg - socket
        along = float(rel @ s_axis)
        lateral = _norm(rel - along * s_axis)
        misaligned = _norm(v)
        in_line = lateral < self.ALIGN_TOL and misaligned < 0.05
        # Already moving in from the stand-off: keep going within the looser CONTINUE_TOL (the first step in
        # sags the tool a millimetre or two; falling back to APPROACH there made the arm chatter for good).
        moving_in = along < self.STANDOFF - 0.003 and lateral < self.CONTINUE_TOL and misaligned < 0.05
        inside = along < self.STANDOFF - 0.02 and lateral < 0.008  # tip already past the opening region
        if (in_line and along < self.STANDOFF + 0.02) or moving_in or inside:
            goal, phase = socket + self.INSERTED * s_axis, ArmPhase.ENGAGE
            if along <= self.INSERTED + 0.005:
                phase = ArmPhase.HOLD
        else:
            goal, phase = socket + self.STANDOFF * s_axis, ArmPhase.APPROACH
            if along < self.STANDOFF - 0.02:
                # Misaligned and close to the socket: back straight out before correcting sideways.
                goal = peg + (self.STANDOFF - along) * s_axis
        tool_goal = goal + align @ (right["pos"] - peg)
        return _Plan(phase, tool_goal, align @ right["rot"], CLOSED)


# ================================================================================================ factory
_EXPERTS: dict[str, type[Expert]] = {"transfer_cube": TransferCubeExpert, "insertion": InsertionExpert}


def make_expert(
    task: str, *, noise_std: float = 0.0, delay_steps: int = 0, skill: float = 1.0, seed: int | None = None,
    break_friction: bool = False,
) -> Expert:
    """The closed-loop scripted expert of `task` ('transfer_cube' / 'insertion'); see `Expert` for the options."""
    get_task(task)  # clear error for unknown names
    return _EXPERTS[task](noise_std=noise_std, delay_steps=delay_steps, skill=skill, seed=seed, break_friction=break_friction)
