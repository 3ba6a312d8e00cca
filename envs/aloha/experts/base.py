"""The scripted experts' shared machinery: `Expert` (state restore, readings, IK, HOME, action assembly, operator
options), the arm phases, and the constants both tasks' experts use. See the package docstring."""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.experts.geometry import FLIP_X, limit_pose, norm, rz, wrap
from lerobot_dagger.envs.aloha.ik import BimanualIK, IKSettings
from lerobot_dagger.envs.aloha.robot import ARM_QPOS, ARMS, START_ARM_POSE, action_limits
from lerobot_dagger.envs.aloha.scene import load_model
from lerobot_dagger.envs.aloha.sim_state import STATE_SPEC, SimState
from lerobot_dagger.schema import ACTION_DIM, GRIPPER_DIMS

if TYPE_CHECKING:
    from lerobot_dagger.envs.registry import TaskSpec

# ------------------------------------------------------------------------------------------------ constants
#: Gripper commands (normalized opening); the env clips them to its action space.
OPEN, CLOSED = 1.0, 0.0
#: Finger slide (m) above which the gripper counts as open enough to descend around an object.
SLIDE_OPEN = 0.048
#: `grasp_hysteresis`: a finger slide (m) below this one (an open gripper rests at ~0.057) has begun to close.
SLIDE_CLOSING = 0.0555
#: Finger slide speed (m/s) below which a closing grip has settled.
SLIDE_SETTLED = 0.02
#: Max tool-point displacement (m) and rotation (rad) commanded per 50 Hz step at skill 1: small steps keep the
#: position servos and the first-order IK away from the instabilities of full jumps.
MAX_STEP_POS = 0.015
MAX_STEP_ROT = 0.04
#: HOME bounds (rad) of each arm's 6 joints: an arm with a joint outside them (waist turned away, a wound-up
#: roll, shoulder / elbow / wrist angle within 0.05 rad of its limit) goes HOME. The IK itself is bounded
#: HOME_IK_MARGIN inside them, so the task phases never drive an arm into HOME (no HOME <-> IK chatter). The
#: waist's bound is each expert's `HOME_WAIST`.
HOME_FOREARM_ROLL = 1.6
HOME_WRIST_ROTATE = 2.8
HOME_LIMIT_MARGIN = 0.05
HOME_IK_MARGIN = 0.1
#: An arm with a joint within HOME_PINNED rad of its IK bound while its tool is more than HOME_FAR m from the
#: task's target also goes HOME: the IK has stalled against its bounds (e.g. an arm wound round backwards,
#: shoulder and wrist at their bounds, creeping at millimetres per step).
HOME_PINNED = 0.02
HOME_FAR = 0.1
#: An arm in REACH whose tool is more than HOME_REACH_GAIN m further from its target than the start pose's tool
#: point is, with its joints more than HOME_DONE from the start pose, also goes HOME: from the far, raised postures
#: a bad policy leaves, the IK's capped Cartesian steps cover 2-3 mm per step (250-330 steps for 0.6-0.75 m),
#: HOME's joint steps reach the start pose in ~15, and the demos' REACHes start there (at most 0.26 m away).
HOME_REACH_GAIN = 0.2
#: An arm in REACH or CARRY whose waist must still turn more than WAIST_TURN rad towards its target (the target's
#: azimuth about the waist axis against the tool point's) gets its waist command pushed one friction dead band
#: further that way: the IK's capped Cartesian steps turn the waist 0.02-0.045 rad, inside its 0.062 rad dead band,
#: so it creeps at ~0.005 rad per step (a 1.3 rad turn: 250 steps). The demos' waists never turn that far.
WAIST_TURN = 0.5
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
#: rather than re-entered. HOME's own joint steps move an arm home at 5-13 rad/s, task motions mostly below 3: at
#: 0.8 an approach whose joints happened to point home was sent HOME with the peg in hand and dropped it.
HOME_MOMENTUM = 4.0
HOME_ALIGN = 0.9
HOME_DONE = 0.3
#: Tool within this distance (m) of its grasp point: close the gripper.
GRASP_TOL = 0.012
#: `grasp_hysteresis`: a closing grip continues within this distance (m) of the grasp point, and a tool below
#: its hover height continues its descent within this horizontal error (m).
HYSTERESIS_GRASP_TOL = 0.02
HYSTERESIS_DESCEND_TOL = 0.015
#: Height (m) above the object of the pre-grasp hover pose.
HOVER = 0.08
#: Tool-point target jitter (m) at skill 0; scaled by (1 - skill).
SKILL_JITTER = 0.01
#: Gripper pitch below horizontal for top grasps (rad), as in ACT's scripted policies.
PICK_PITCH = np.deg2rad(60.0)


def grip_slide(width: float) -> float:
    """Finger slide (m) when gripping an object `width` m wide (a linear fit to the scenes' cube and socket grips)."""
    return 0.021 + 0.53 * width


#: Neutral gripper orientations (world-from-gripper): local x (the pointing direction) towards the middle of the
#: table, local y (the closing direction) along ±world y, local z up.
NEUTRAL_ROT = {"left": np.eye(3), "right": rz(np.pi)}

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
        rolls, e.g. after random joint targets; or raised far off its reach target) where differential IK would
        stall or creep: it moves back towards the start pose in joint space, then the task phases take over again.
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
class Plan:
    """One arm's decision: phase, tool-point target (world, m / rotation matrix) and gripper command."""

    phase: ArmPhase
    pos: np.ndarray
    rot: np.ndarray
    gripper: float
    #: (6,) joint targets that bypass the IK (HOME only).
    joints: np.ndarray | None = None


class Expert:
    """Base class: state restore and validation, IK, action assembly, operator options.

    Subclasses implement `_read(state) -> readings` (object poses, contacts and `_arm_readings` per arm of the
    restored state) and `_plan(readings) -> dict[arm, Plan]`; `make_expert` builds the one a `TaskSpec` names.

    Args:
        task: the `TaskSpec` of the states this expert labels (its `expert` must be this class).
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
        grasp_hysteresis: consistent labels at the grasp's thresholds, from the state alone: an arm whose fingers
            have begun to close (slide below SLIDE_CLOSING, or closing faster than SLIDE_SETTLED) within
            HYSTERESIS_GRASP_TOL of the grasp point keeps closing (rising 1 cm when its fingertips touch the table),
            and a tool already below its hover height keeps descending within HYSTERESIS_DESCEND_TOL horizontally.
            Off: states on either side of the 1.2 cm / 1 cm thresholds, or of the fingertips' first table touch,
            get opposite labels (close / re-open, descend / rise), which a learner averages into half-closed,
            hovering commands.
    """

    IK_SETTINGS = IKSettings()
    #: HOME bound (rad) of the waist (see HOME_FOREARM_ROLL): an arm turned further away goes HOME, and the IK
    #: turns it at most HOME_IK_MARGIN less.
    HOME_WAIST = 1.0

    def __init__(
        self, task: TaskSpec, *, noise_std: float = 0.0, delay_steps: int = 0, skill: float = 1.0,
        seed: int | None = None, break_friction: bool = False, grasp_hysteresis: bool = False,
    ):
        if not isinstance(self, task.expert):
            raise ValueError(f"{type(self).__name__} cannot label task {task.name!r}, whose expert is "
                f"{task.expert.__name__}")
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
        self.grasp_hysteresis = bool(grasp_hysteresis)
        self.rng = np.random.default_rng(seed)
        self.task = task
        self.model = load_model(task.mjcf)
        self.data = mujoco.MjData(self.model)
        self._home_bounds = self._home_joint_bounds()
        self._ik_bounds = self._home_bounds + np.array([HOME_IK_MARGIN, -HOME_IK_MARGIN])
        self.ik = BimanualIK(self.model, self.IK_SETTINGS, joint_bounds=self._ik_bounds)
        self._state_size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        # The arm joints precede the objects' free joints, so their dof indices equal their qpos indices.
        self._arm_dof = {arm: np.array([self.model.jnt_dofadr[j] for j in ARM_QPOS[arm]]) for arm in ARMS}
        # Position actuator gains of the 6 arm joints (biasprm[1] = -kp), for gravity feed-forward.
        self._kp = {
            "left": self.model.actuator_gainprm[0:6, 0].copy(),
            "right": self.model.actuator_gainprm[8:14, 0].copy(),
        }
        # Friction dead band (rad) of each arm joint, frictionloss / kp: a position error below it moves nothing.
        self._dead_band = {arm: self.model.dof_frictionloss[self._arm_dof[arm]] / self._kp[arm] for arm in ARMS}
        self._home_step = np.clip(self._dead_band["left"], HOME_STEP, HOME_STEP_MAX)
        start = mujoco.MjData(self.model)
        start.qpos[: len(START_ARM_POSE)] = START_ARM_POSE
        mujoco.mj_kinematics(self.model, start)
        self._start_tool = {arm: self.ik.tool_pose(start, arm)[0] for arm in ARMS}
        # The waist hinge of each arm (its joint id: the arm joints come first, one qpos value each).
        self._waist_joint = {arm: int(np.flatnonzero(self.model.jnt_qposadr == ARM_QPOS[arm][0])[0]) for arm in ARMS}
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
        # The limits of AlohaEnv.action_space, as float64.
        low, high = action_limits(self.model)
        # float32 rounding of the env's Box could put a float64 bound just outside it: stay strictly inside.
        return np.nextafter(low.astype(np.float32), np.inf).astype(np.float64), np.nextafter(
            high.astype(np.float32), -np.inf
        ).astype(np.float64)

    def _restore(self, state: SimState) -> None:
        if not isinstance(state, SimState):
            raise TypeError(f"Expert expects a SimState from env.unwrapped.get_state(), got {type(state).__name__}")
        if state.task != self.task.name:
            raise ValueError(f"State is of task {state.task!r}, but this expert labels {self.task.name!r}")
        physics = np.asarray(state.physics)
        if physics.shape != (self._state_size,):
            raise ValueError(
                f"State physics vector has shape {physics.shape}, expected ({self._state_size},) for {self.task.name!r}"
            )
        if not np.all(np.isfinite(physics)):
            raise ValueError("State physics vector has non-finite values")
        mujoco.mj_setState(self.model, self.data, physics, STATE_SPEC)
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

    def _plan(self, r: dict) -> dict[str, Plan]:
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
            targets[arm] = limit_pose(cur["pos"], cur["rot"], pos, rot, max_pos, max_rot)
        q = self.ik.solve(self.data.qpos, targets)
        action = np.empty(ACTION_DIM)
        for i, arm in enumerate(ARMS):
            # Gravity feed-forward: a position actuator holds q only if ctrl = q + qfrc_bias / kp.
            bias = self.data.qfrc_bias[self._arm_dof[arm]]
            joints = q[ARM_QPOS[arm]] if plans[arm].joints is None else plans[arm].joints
            if plans[arm].joints is None:
                joints = self._waist_push(arm, plans[arm], readings[arm]["pos"], joints)
                if self.break_friction:
                    joints = self._break_friction(arm, joints)
            action[7 * i : 7 * i + 6] = joints + bias / self._kp[arm]
            action[GRIPPER_DIMS[i]] = plans[arm].gripper
        return action

    def _break_friction(self, arm: str, joints: np.ndarray) -> np.ndarray:
        """(6,) joint targets, resting shoulder / elbow joints pushed a full dead band (see `break_friction`)."""
        cur = self.data.qpos[ARM_QPOS[arm][:3]]
        vel = self.data.qvel[self._arm_dof[arm][:3]]
        dead = self._dead_band[arm][:3]
        step = joints[:3] - cur
        stalled = (np.abs(vel) < STALL_VEL) & (np.abs(step) > STALL_TOL) & (np.abs(step) < dead)
        out = joints.copy()
        out[:3] = np.where(stalled, cur + np.sign(step) * dead, joints[:3])
        return out

    def _waist_push(self, arm: str, plan: Plan, tool_pos: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """(6,) joint targets, the waist's pushed one dead band on towards a far target (see WAIST_TURN)."""
        if plan.phase not in (ArmPhase.REACH, ArmPhase.CARRY):
            return joints
        j = self._waist_joint[arm]
        anchor, axis = self.data.xanchor[j], self.data.xaxis[j]
        azimuth = lambda p: np.arctan2(p[1] - anchor[1], p[0] - anchor[0])  # noqa: E731
        turn = wrap(float(azimuth(plan.pos) - azimuth(tool_pos)), 2 * np.pi) * np.sign(axis[2])
        step = joints[0] - self.data.qpos[ARM_QPOS[arm][0]]
        if abs(turn) < WAIST_TURN or np.sign(step) != np.sign(turn):
            return joints
        out = joints.copy()
        out[0] += np.sign(turn) * self._dead_band[arm][0]
        return out

    def _unwound(self, arm: str, cur_rot: np.ndarray, plan: Plan) -> np.ndarray:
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
        return rot @ FLIP_X if abs(q5 + flipped) < abs(q5 + roll) else rot

    def _home_joint_bounds(self) -> np.ndarray:
        """(6, 2) HOME bounds of an arm's joints (see HOME_WAIST etc.)."""
        rng = self.model.jnt_range[ARM_QPOS["left"]]
        bounds = rng + np.array([HOME_LIMIT_MARGIN, -HOME_LIMIT_MARGIN])
        for j, lim in ((0, self.HOME_WAIST), (3, HOME_FOREARM_ROLL), (5, HOME_WRIST_ROTATE)):
            bounds[j] = (-lim, lim)
        return bounds

    def _needs_home(self, arm: str) -> bool:
        qa = self.data.qpos[ARM_QPOS[arm]]
        lo, hi = self._home_bounds[:, 0], self._home_bounds[:, 1]
        if np.any((qa < lo) | (qa > hi)):
            return True
        way = START_ARM_POSE[ARM_QPOS[arm]] - qa
        dist = norm(way)
        if dist < HOME_DONE:
            return False
        v = self.data.qvel[self._arm_dof[arm]]
        vnorm = norm(v)
        speed = float(v @ way) / dist
        return speed > HOME_MOMENTUM and speed > HOME_ALIGN * vnorm

    def _ik_stalled(self, arm: str, tool_pos: np.ndarray, target: np.ndarray) -> bool:
        """Whether `arm` has a joint pinned at its IK bound while its tool is far from `target` (HOME_PINNED)."""
        if norm(target - tool_pos) < HOME_FAR:
            return False
        qa = self.data.qpos[ARM_QPOS[arm]]
        lo, hi = self._ik_bounds[:, 0], self._ik_bounds[:, 1]
        return bool(np.any((qa < lo + HOME_PINNED) | (qa > hi - HOME_PINNED)))

    def _far_reach(self, arm: str, plan: Plan, tool_pos: np.ndarray) -> bool:
        """Whether `arm`, more than HOME_DONE from the start pose, reaches for a target the start pose's tool point
        is more than HOME_REACH_GAIN m nearer to (see HOME_REACH_GAIN)."""
        if plan.phase != ArmPhase.REACH:
            return False
        if norm(plan.pos - tool_pos) - norm(plan.pos - self._start_tool[arm]) < HOME_REACH_GAIN:
            return False
        return norm(START_ARM_POSE[ARM_QPOS[arm]] - self.data.qpos[ARM_QPOS[arm]]) > HOME_DONE

    def _plans(self, r: dict) -> dict[str, Plan]:
        """The task's plans, with HOME overriding an arm whose joints are far out of the task's postures."""
        plans = self._plan(r)
        for arm in ARMS:
            plan, tool = plans[arm], r[arm]
            if tool["on_table"] and plan.phase in (ArmPhase.IDLE, ArmPhase.APPROACH, ArmPhase.RETREAT):
                # Fingers on the table on the way somewhere else (e.g. left there by a bad policy): the IK's
                # first-order step can press them on; lift straight up first.
                plans[arm] = Plan(plan.phase, tool["pos"] + np.array([0.0, 0.0, 0.03]), tool["rot"], plan.gripper)
            if (self._needs_home(arm) or self._ik_stalled(arm, tool["pos"], plans[arm].pos)
                    or self._far_reach(arm, plans[arm], tool["pos"])):
                qa = self.data.qpos[ARM_QPOS[arm]]
                way = START_ARM_POSE[ARM_QPOS[arm]] - qa
                # Each joint steps by up to its HOME step: a full step per joint (rather than one straight
                # joint-space line) keeps every joint's command error large enough to break its friction (a
                # folded elbow at its limit stays jammed otherwise).
                limit = self._home_step * self.skill
                step = np.clip(way, -limit, limit)
                # The gripper does what the task phase says: an arm holding its object keeps it on the way home.
                plans[arm] = Plan(ArmPhase.HOME, r[arm]["pos"], r[arm]["rot"], plans[arm].gripper, joints=qa + step)
        return plans

    # -------------------------------------------------------------------------------------- shared pieces
    def _pick_plan(
        self, arm: str, tool: dict, grasp_pos: np.ndarray, rot: np.ndarray, width: float, hover: float = HOVER
    ) -> Plan:
        """Top grasp of a free object at `grasp_pos` with orientation `rot`: reach, descend, close.

        `width` (m) is the object's width between the fingers: a closing gripper whose slide has gone below
        the slide of that width (minus a margin) has missed, and opens again.
        Markov rules: close when the tool is within GRASP_TOL of the grasp point and the fingers are not closed
        past the object's width (or both fingers already touch the object); descend when the (open) tool is above
        the grasp point within 1 cm horizontally; otherwise reach the hover pose, rising first when low so as not
        to sweep the object.
        """
        offset = tool["pos"] - grasp_pos
        horizontal = norm(offset[:2])
        if tool["grasp"]:
            return Plan(ArmPhase.CLOSE, grasp_pos, rot, CLOSED)
        not_missed = tool["slide"] > grip_slide(width) - 0.004
        closing = self.grasp_hysteresis and (tool["slide"] < SLIDE_CLOSING or tool["slide_vel"] < -SLIDE_SETTLED)
        keep_closing = closing and not_missed and norm(offset) < HYSTERESIS_GRASP_TOL
        if tool["on_table"]:
            if keep_closing:  # fingertips on the table while closing: rise a little and go on closing
                return Plan(ArmPhase.CLOSE, tool["pos"] + np.array([0.0, 0.0, 0.01]), rot, CLOSED)
            # Fingers stuck on the table (they cannot close there): lift straight up, open.
            return Plan(ArmPhase.REACH, tool["pos"] + np.array([0.0, 0.0, 0.03]), rot, OPEN)
        if keep_closing or (not_missed and norm(offset) < GRASP_TOL):
            return Plan(ArmPhase.CLOSE, grasp_pos, rot, CLOSED)
        hover_pos = grasp_pos + np.array([0.0, 0.0, hover])
        descending = self.grasp_hysteresis and offset[2] < hover - 0.01
        reach = HYSTERESIS_DESCEND_TOL if descending else 0.01
        if horizontal < reach and -0.005 < offset[2] < hover + 0.02 and tool["slide"] > SLIDE_OPEN:
            return Plan(ArmPhase.DESCEND, grasp_pos, rot, OPEN)
        if offset[2] < 0.6 * hover and horizontal > reach:
            # Low and off to the side (e.g. after a missed grasp): go up first.
            up = np.array([tool["pos"][0], tool["pos"][1], grasp_pos[2] + hover])
            return Plan(ArmPhase.REACH, up, rot, OPEN)
        return Plan(ArmPhase.REACH, hover_pos, rot, OPEN)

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
    def _shift_plan(phase: ArmPhase, tool: dict, obj_pos: np.ndarray, obj_goal: np.ndarray, rot, gripper) -> Plan:
        """Move a held object to `obj_goal` by moving the tool by (goal - object)."""
        return Plan(phase, tool["pos"] + (obj_goal - obj_pos), rot, gripper)
