"""The transfer-cube expert: the right arm picks the cube and hands it over to the left arm."""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.experts.base import (
    CLOSED,
    GRASP_TOL,
    NEUTRAL_ROT,
    OPEN,
    PICK_PITCH,
    SLIDE_OPEN,
    ArmPhase,
    Expert,
    Plan,
    grip_slide,
)
from lerobot_dagger.envs.aloha.experts.geometry import norm, rx, ry, rz, yaw_about_up


class TransferCubeExpert(Expert):
    """Right arm picks the cube and brings it to the meeting point; left arm takes it; right arm lets go.

    Phases (right arm / left arm):
        cube free → right REACH / DESCEND / CLOSE, left IDLE;
        right holds it away from the meeting point → right CARRY, left IDLE (waits in its stand-off pose);
        right holds it at the meeting point → right HOLD, left APPROACH / ENGAGE / CLOSE;
        left holds it → right RELEASE then RETREAT, left HOLD (keeps the cube at the meeting point).
    """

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
    PICK_ROT = NEUTRAL_ROT["right"] @ ry(PICK_PITCH)
    #: Left arm rolled 90° about its pointing axis: fingers close along world z, on the cube's top/bottom.
    LEFT_ROT = NEUTRAL_ROT["left"] @ rx(np.pi / 2)

    def __init__(self, task, **options):
        super().__init__(task, **options)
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
        left_wait = Plan(ArmPhase.IDLE, self.MEET - np.array([self.STANDOFF, 0, 0]), self.LEFT_ROT, OPEN)
        right_rest = self.MEET + np.array([0.12, 0.0, 0.03])

        if self._holds(left, box, 0.04, on_table=True):
            # Handover done on the left side: left keeps the cube at the meeting point, right lets go and leaves.
            l_plan = self._shift_plan(ArmPhase.HOLD, left, box, self.MEET, self.LEFT_ROT, CLOSED)
            if right["touch_any"] and right["slide"] < SLIDE_OPEN:
                r_plan = Plan(ArmPhase.RELEASE, right["pos"], right["rot"], OPEN)
            else:
                r_plan = Plan(ArmPhase.RETREAT, right_rest, self.PICK_ROT, OPEN)
            return {"left": l_plan, "right": r_plan}

        right_holds = self._holds(right, box, 0.04, r["box_on_table"])
        if right_holds:
            if norm(box - self.MEET) > self.MEET_TOL:
                r_plan = self._shift_plan(ArmPhase.CARRY, right, box, self.MEET, self.PICK_ROT, CLOSED)
                return {"left": left_wait, "right": r_plan}
            r_plan = self._shift_plan(ArmPhase.HOLD, right, box, self.MEET, self.PICK_ROT, CLOSED)
            return {"left": self._left_take(left, box), "right": r_plan}

        if right["grasp"]:  # fingers on the cube, still closing
            return {"left": left_wait, "right": Plan(ArmPhase.CLOSE, right["pos"], right["rot"], CLOSED)}

        # Cube free (on the table, dropped, or pushed): the right arm (re-)grasps it where it is, yaw-aligned.
        yaw = yaw_about_up(r["box_rot"], np.pi / 2)
        rot = rz(yaw) @ self.PICK_ROT
        grasp = box + np.array([0.0, 0.0, self.GRASP_DZ])
        r_plan = self._pick_plan("right", right, grasp, rot, width=0.04)
        if left["touch_any"]:
            # The left arm is in the way of a free cube (e.g. a failed handover): open and back off.
            return {"left": Plan(ArmPhase.RETREAT, left_wait.pos, self.LEFT_ROT, OPEN), "right": r_plan}
        return {"left": left_wait, "right": r_plan}

    def _left_take(self, left: dict, box: np.ndarray) -> Plan:
        """Left arm takes the cube presented at the meeting point: stand-off, move in along +x, close.

        The joints' friction (frictionloss up to 60 N m against position gains of 800-1600 N m/rad) can leave
        the tool a centimetre off a target it is already close to; so the lateral (y, z) part of the target
        leads the cube by the remaining lateral error (up to LEAD cm), and moving in is allowed from LATERAL_TOL.
        """
        offset = left["pos"] - box
        lateral = norm(offset[1:])
        lead = np.zeros(3)
        lead[1:] = -offset[1:] * min(1.0, self.LEAD / max(lateral, 1e-9))
        if left["grasp"] or (norm(offset) < GRASP_TOL and left["slide"] > grip_slide(0.04) - 0.004):
            return Plan(ArmPhase.CLOSE, box, self.LEFT_ROT, CLOSED)
        if lateral < self.LATERAL_TOL and -self.STANDOFF - 0.02 < offset[0] < 0.01 and left["slide"] > SLIDE_OPEN:
            return Plan(ArmPhase.ENGAGE, box + lead, self.LEFT_ROT, OPEN)
        return Plan(ArmPhase.APPROACH, box - np.array([self.STANDOFF, 0, 0]) + lead, self.LEFT_ROT, OPEN)
