"""`bc`: behaviour cloning — every episode is an expert demonstration (the baseline at an equal label budget).

Optionally with DART-style disturbances (Laskey et al., 2017, "DART: Noise Injection for Robust Imitation
Learning"): the executed action is the expert's plus temporally correlated Gaussian noise on the arm joints, while
the recorded label stays the expert's clean action. The demonstrations then visit (and label) states slightly off
the expert's own path, the states a learner's small errors lead to, at no extra label cost per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_dagger.schema import ARM_JOINT_DIMS, ControlSource
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, register_strategy, require


@StrategyConfig.register_subclass("bc")
@dataclass
class BCConfig(StrategyConfig):
    """More expert demonstrations per round; the learner never acts."""

    # DART disturbance (rad): the stationary std of the noise added to the executed arm joint targets (grippers
    # untouched); 0 = plain demonstrations. Labels are always the clean action.
    execution_noise_std: float = 0.0
    # Per-step correlation of that noise in [0, 1) (AR(1): 0 = white noise, 0.9 ≈ a 10-step, 0.2 s correlation
    # time), so the disturbance moves the arm rather than jittering it inside the joints' friction dead band.
    execution_noise_corr: float = 0.9

    @property
    def needs_policy(self) -> bool:
        return False

    def validate(self) -> None:
        require(
            math.isfinite(self.execution_noise_std) and self.execution_noise_std >= 0,
            f"bc.execution_noise_std={self.execution_noise_std!r} is invalid; expected a finite value >= 0 (rad)",
        )
        require(
            math.isfinite(self.execution_noise_corr) and 0 <= self.execution_noise_corr < 1,
            f"bc.execution_noise_corr={self.execution_noise_corr!r} is invalid; expected a value in [0, 1)",
        )


_DEMO = Decision(source=ControlSource.EXPERT, labeled=True)


@register_strategy(BCConfig)
class BCStrategy(Strategy):
    def reset(self, rng):
        self._rng = rng
        self._noise = None  # the disturbance of the previous step (None: none yet)

    def decide(self, policy_action, expert_action, signals=None):
        return _DEMO

    def execute(self, decision, policy_action, expert_action):
        std, corr = self.config.execution_noise_std, self.config.execution_noise_corr
        if std == 0:
            return expert_action
        draw = self._rng.normal(0.0, std, size=len(ARM_JOINT_DIMS))
        # Stationary AR(1): the first draw already has the stationary std.
        self._noise = draw if self._noise is None else corr * self._noise + math.sqrt(1 - corr**2) * draw
        executed = np.array(expert_action, dtype=np.float64)
        executed[ARM_JOINT_DIMS] += self._noise
        return executed.astype(np.asarray(expert_action).dtype)
