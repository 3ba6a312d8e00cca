"""The insertion expert: the left arm holds the socket up, the right arm brings the peg in along its axis."""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.experts.base import CLOSED, NEUTRAL_ROT, PICK_PITCH, ArmPhase, Expert, Plan
from lerobot_dagger.envs.aloha.experts.geometry import norm, rotation_between, ry, rz, wrap
from lerobot_dagger.envs.aloha.ik import IKSettings, so3_exp, so3_log


class InsertionExpert(Expert):
    """Left arm picks the socket, right arm the peg; both lift; the right arm inserts the peg into the socket.

    Phases: each arm REACH / DESCEND / CLOSE on its object, then CARRY to its meeting pose. The left arm then
    HOLDs the socket there. Once the socket is held in the air, the right arm APPROACHes a stand-off pose with
    the peg in line with the socket's axis (aligning position and axis from the current poses of both), then
    ENGAGEs along that axis until the peg touches the pin, and HOLDs.
    """

    IK_SETTINGS = IKSettings(wrist_rotate_posture_cost=3e-2)
    #: A socket pushed to a back or front corner of the left arm's side needs the waist past 0.9 rad (the
    #: IK's bound at the base's 1.0) to reach it with the gripper square to its axis.
    HOME_WAIST = 1.3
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
    #: fingertip grip lets the peg swing a little about the fingers; correcting all of it at once chases that
    #: swing until the peg slips out, a fraction damps it.
    ALIGN_GAIN = 0.3
    #: Grasp points along each object's axis (m) from its centre, towards the arm holding it, and heights.
    GRASP_ALONG = 0.02
    GRASP_DZ = 0.012
    MIN_GRASP_Z = 0.026
    #: Socket from the side at ACT's 60° pitch; the thin, low peg straight from above (at 60° the pitched
    #: fingertips hit the table before they reach around the 2 cm peg, and the grip slips when lifting).
    PICK_ROT = {"left": NEUTRAL_ROT["left"] @ ry(PICK_PITCH), "right": NEUTRAL_ROT["right"] @ ry(np.pi / 2)}

    def __init__(self, task, **options):
        super().__init__(task, **options)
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
        yaw = wrap(float(np.arctan2(axis[1], axis[0])) - (0.0 if towards_x > 0 else np.pi), 2 * np.pi)
        rot = rz(yaw) @ self.PICK_ROT[arm]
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
            near = norm(socket - self.SOCKET_GOAL) < 0.03
            phase = ArmPhase.HOLD if near else ArmPhase.CARRY
            # Keep the socket's axis level and along x, whatever it slipped to in the grip (a tilted socket
            # asks the peg arm for an orientation its friction-bound wrist reaches only slowly): rotate the
            # gripper by the rotation taking the socket's axis onto +x, about the socket centre.
            s_axis = self._axis_towards(r["socket_rot"], np.array([1.0, 0.0, 0.0]))
            level = rotation_between(s_axis, np.array([1.0, 0.0, 0.0]))
            tool_goal = self.SOCKET_GOAL + level @ (left["pos"] - socket)
            l_plan = Plan(phase, tool_goal, level @ left["rot"], CLOSED)
        elif left["grasp"]:
            l_plan = Plan(ArmPhase.CLOSE, left["pos"], left["rot"], CLOSED)
        else:
            l_plan = self._pick("left", left, socket, r["socket_rot"], towards_x=-1.0, width=0.044)
        # Present the peg only to a socket held still at its goal (aligning to a moving socket shakes the peg).
        socket_ready = left_holds and not r["socket_on_table"] and norm(socket - self.SOCKET_GOAL) < 0.03

        # ---- right arm: peg
        right_holds = self._holds(right, peg, 0.02, r["peg_on_table"])
        if not right_holds:
            if right["grasp"]:
                r_plan = Plan(ArmPhase.CLOSE, right["pos"], right["rot"], CLOSED)
            else:
                r_plan = self._pick("right", right, peg, r["peg_rot"], towards_x=1.0, width=0.02)
            return {"left": l_plan, "right": r_plan}
        if not socket_ready:
            r_plan = self._shift_plan(ArmPhase.CARRY, right, peg, self.PEG_WAIT, self.PICK_ROT["right"], CLOSED)
            return {"left": l_plan, "right": r_plan}
        return {"left": l_plan, "right": self._insert(r, right)}

    def _insert(self, r, right) -> Plan:
        """Align the held peg with the socket's axis (a damped correction, see ALIGN_GAIN), then push it in along
        that axis (rigid grasp assumed)."""
        peg, socket = r["peg_pos"], r["socket_pos"]
        s_axis = self._axis_towards(r["socket_rot"], peg - socket)  # socket axis, pointing out towards the peg
        p_axis = self._axis_towards(r["peg_rot"], -s_axis)  # peg axis, pointing into the socket
        # Rotation taking the peg's axis onto -s_axis (the minimal one), applied about the peg centre.
        align = so3_exp(self.ALIGN_GAIN * so3_log(rotation_between(p_axis, -s_axis)))
        rel = peg - socket
        along = float(rel @ s_axis)
        lateral = norm(rel - along * s_axis)
        misaligned = norm(np.cross(p_axis, -s_axis))  # sine of the peg-socket angle
        in_line = lateral < self.ALIGN_TOL and misaligned < 0.05
        # Already moving in from the stand-off: keep going within the looser CONTINUE_TOL (the first step in
        # sags the tool a millimetre or two; falling back to APPROACH there would make the arm chatter).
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
        return Plan(phase, tool_goal, align @ right["rot"], CLOSED)
