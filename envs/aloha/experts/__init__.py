"""Closed-loop, Markov scripted experts for the ALOHA scenes, in the learner's 14-D joint action space.

An expert answers "what should the robot do *here*?" for any simulator state, including states the learner
reached by its own mistakes. Each call:

1. restores the `SimState` into the expert's own `MjData` (mj_setState + mj_forward) and reads the physical
   situation: object poses, tool-point poses, finger openings and velocities, finger/object contacts;
2. infers each arm's phase (`ArmPhase`) from that situation alone (no time index, no memory);
3. computes tool-point targets from the *current* object poses, limits them to a few centimetres from where
   the tools are now, and turns them into joint targets with damped least-squares differential IK (`ik.BimanualIK`);
4. adds gravity feed-forward (the position actuators have no integral action, so a joint target equal to the
   wanted pose would sag by qfrc_bias / kp), and a friction dead band to the waist of an arm that must still turn
   it far (`base.WAIST_TURN`: the IK's small steps alone would leave it creeping inside its friction).

So the action is a function of the state only: the same state reached through two histories gets the same
label, and after a drop, a bad grasp or a detour the expert re-plans from where things are.

Options that make it a stand-in for a human operator (all off by default) act in `act()` only:
`noise_std` (Gaussian action noise, DART-style), `delay_steps` (reaction delay: `act` returns the action for the
state `delay_steps` calls ago; this one deliberately breaks the Markov property, call `reset()` between
episodes; `reset(seed)` also reseeds the noise per episode) and `skill` < 1 (slower moves and a jittered, less
precise target). `label()` returns the clean labels (a DAgger dataset should store those), except that `skill`
also slows the clean labels down.

Build one with `lerobot_dagger.envs.make_expert(task, ...)`: each task's expert class is its `TaskSpec.expert`.
Modules: `base` (`Expert`, the phases, shared constants), `geometry`, `transfer_cube`, `insertion`.
"""

from __future__ import annotations

from lerobot_dagger.envs.aloha.experts.base import ArmPhase, Expert, ExpertPhase
from lerobot_dagger.envs.aloha.experts.insertion import InsertionExpert
from lerobot_dagger.envs.aloha.experts.transfer_cube import TransferCubeExpert

__all__ = ["ArmPhase", "Expert", "ExpertPhase", "InsertionExpert", "TransferCubeExpert"]
