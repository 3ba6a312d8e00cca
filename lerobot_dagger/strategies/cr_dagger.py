"""`cr_dagger`: Compliant Residual DAgger's operator (Xu et al. 2025, seed `003_43a7c11ab0ae2931.txt`), simulated.

CR-DAgger's operator does not take over: the learner keeps executing its own chunks while the human, through a
compliant handle, adds "low-amplitude, continuous deltas rather than full teleoperation" at the first sign of drift.
The recorded correction is the executed action (nominal + delta); a residual head on the frozen base learns the
delta (`--train.mode=residual`: target = action − base action on `intervention` frames, zero elsewhere).

Simulated here with the expert as the operator. The gate is HG-DAgger's (`hg_dagger`: ‖π(s) − π*(s)‖ above
`threshold` for `window` steps engages, below `release_threshold` for `release_window` steps releases), with
lower default thresholds (the first sign of drift, not a failure about to happen) and no minimum duration. While
engaged, the executed action is the learner's proposal plus the expert's correction clipped per dimension::

    push = clip(π*(s) − π(s), −max_push, +max_push)     # max_joint_push (rad) on joints, max_gripper_push on grippers
    executed = label = π(s) + push                       # control_source=corrected, intervention, correction

so the executed action never leaves a band of ±max_push around the learner's own, and the episode stays on the
state distribution of the learner plus small corrections, the one the composite base + residual meets. The
learner's queued chunk is kept while the operator pushes (no handover: `Decision.expert_acts` is False).
`expert_action` keeps the expert's full label (π*(s)) for analysis; `action` is the corrected one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_dagger.schema import ACTION_DIM, ARM_JOINT_DIMS, GRIPPER_DIMS, ControlSource, Segment
from lerobot_dagger.strategies.base import Decision, StrategyConfig, register_strategy, require
from lerobot_dagger.strategies.hg_dagger import HGDAggerConfig, HGDAggerStrategy


@StrategyConfig.register_subclass("cr_dagger")
@dataclass
class CRDAggerConfig(HGDAggerConfig):
    threshold: float = 0.1  # Push once ||policy - expert|| exceeded this for `window` steps (drift's first sign).
    release_threshold: float = 0.05  # Stop once it stayed below this (<= threshold) for `release_window` steps.
    min_takeover_steps: int = 0  # The fewest steps of pushing before it may stop.
    max_joint_push: float = 0.05  # The largest push on an arm joint in one step (rad).
    max_gripper_push: float = 0.2  # The largest push on a gripper in one step (normalized opening, 0..1).

    def validate(self) -> None:
        super().validate()
        for name in ("max_joint_push", "max_gripper_push"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, f"strategy.{name} must be > 0, got {value}")

    def push_bound(self) -> np.ndarray:
        """(14,) per-dimension bound of a push (joints `max_joint_push`, grippers `max_gripper_push`)."""
        bound = np.empty(ACTION_DIM, dtype=np.float64)
        bound[ARM_JOINT_DIMS] = self.max_joint_push
        bound[list(GRIPPER_DIMS)] = self.max_gripper_push
        return bound


@register_strategy(CRDAggerConfig)
class CRDAggerStrategy(HGDAggerStrategy):
    config: CRDAggerConfig

    def __init__(self, config: CRDAggerConfig, round_index: int, gate=None):
        super().__init__(config, round_index, gate)
        self.bound = config.push_bound()  # once per round, not per step

    def reset(self, rng):
        super().reset(rng)
        self.pushes = 0
        self.clipped = 0

    def decide(self, policy_action, expert_action, signals=None):
        gate = super().decide(policy_action, expert_action, signals)
        if not gate.intervention:
            return gate
        proposal = np.asarray(policy_action, dtype=np.float64)
        wanted = np.asarray(expert_action, dtype=np.float64) - proposal
        push = np.clip(wanted, -self.bound, self.bound)
        self.pushes += 1
        self.clipped += int(np.any(np.abs(wanted) > self.bound))
        corrected = (proposal + push).astype(np.asarray(policy_action).dtype)
        return Decision(ControlSource.CORRECTED, labeled=True, intervention=True, gate_score=gate.gate_score,
                        segment=Segment.CORRECTION, label=corrected)

    def execute(self, decision, policy_action, expert_action):
        return decision.label if decision.label is not None else policy_action

    def episode_stats(self) -> dict:
        """`pushes`: steps with a correction; `clipped_pushes`: those where the bound cut the expert's delta."""
        return super().episode_stats() | {"pushes": self.pushes, "clipped_pushes": self.clipped}
