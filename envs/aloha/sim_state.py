"""`SimState`: a complete, copyable snapshot of one ALOHA env's simulation (what `AlohaEnv.get_state()` returns
and the experts label)."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.robot import N_ARM_QPOS

#: Which physics quantities a snapshot holds: everything that determines the next step (incl. solver warm start).
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class SimState:
    """A complete, copyable snapshot of one env's simulation.

    Attributes:
        task: task name (a `TaskSpec.name`); a state only restores into an env of the same task.
        step: control steps since reset.
        qpos: (nq,) generalized positions: 16 arm values (6 joints + 2 finger slides per arm) then 7 per object.
        qvel: (nv,) generalized velocities.
        physics: MuJoCo's full integration state (`mj_getState(..., STATE_SPEC)`): time, qpos, qvel, actuator
            state, controls, applied forces and the solver warm start; restoring it is bit-exact.
    """

    task: str
    step: int
    qpos: np.ndarray = field(repr=False)
    qvel: np.ndarray = field(repr=False)
    physics: np.ndarray = field(repr=False)

    def __post_init__(self):
        for name in ("qpos", "qvel", "physics"):
            value = np.array(getattr(self, name), dtype=np.float64)  # own copy, read-only: snapshots never alias
            value.flags.writeable = False
            object.__setattr__(self, name, value)

    @property
    def environment_state(self) -> np.ndarray:
        """Object poses: qpos after the two arms."""
        return self.qpos[N_ARM_QPOS:]
