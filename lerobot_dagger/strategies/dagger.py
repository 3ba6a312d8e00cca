"""`dagger`: DAgger with β-mixing (Ross, Gordon & Bagnell 2011).

At every step the expert acts with probability β_r, else the learner; every visited state is labelled by the
expert. β_r follows a schedule over corrective rounds r = 1, 2, ...:

- constant:    β_r = beta
- linear:      β_r = max(beta_min, beta - slope · (r - 1))
- exponential: β_r = max(beta_min, beta · decay^(r - 1))

`block` steps share one coin flip (1 = the paper's per-step mixture). A chunking policy executes `n_action_steps`
of a chunk open loop, and the training view counts an expert run's chunk targets only until the learner's first
step; with a block of the chunk's executed length the expert's turns are whole chunks (labels an open-loop chunk
can follow) and the learner's turns are its own chunks, not single steps of them.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_dagger.schema import ControlSource
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, register_strategy, require

SCHEDULES = ("constant", "linear", "exponential")


@StrategyConfig.register_subclass("dagger")
@dataclass
class DAggerConfig(StrategyConfig):
    # Probability that the expert acts at a step in round 1 (0 = pure learner rollouts, 1 = demonstrations).
    beta: float = 0.5
    # β over the rounds: "constant" | "linear" (β − slope·(r−1)) | "exponential" (β·decay^(r−1)), floored at beta_min.
    schedule: str = "constant"
    # linear: β decrease per round
    slope: float = 0.1
    # exponential: β multiplier per round
    decay: float = 0.5
    # floor of the decaying schedules
    beta_min: float = 0.0
    # Control steps per coin flip (1 = per step; e.g. the policy's n_action_steps: whole chunks to either side).
    block: int = 1

    def validate(self) -> None:
        require(0.0 <= self.beta <= 1.0, f"strategy.beta must be in [0, 1], got {self.beta}")
        require(self.schedule in SCHEDULES, f"strategy.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        require(self.slope >= 0.0, f"strategy.slope must be >= 0, got {self.slope}")
        require(0.0 < self.decay <= 1.0, f"strategy.decay must be in (0, 1], got {self.decay}")
        require(
            0.0 <= self.beta_min <= self.beta,
            f"strategy.beta_min must be in [0, beta={self.beta}], got {self.beta_min}",
        )
        require(isinstance(self.block, int) and self.block >= 1,
                f"strategy.block must be an integer >= 1, got {self.block!r}")

    def beta_at(self, round_index: int) -> float:
        """β of corrective round `round_index` (≥ 1)."""
        self.validate()
        if round_index < 1:
            raise ValueError(f"β is defined for corrective rounds >= 1, got round {round_index}")
        k = round_index - 1
        if self.schedule == "constant":
            return self.beta
        if self.schedule == "linear":
            return max(self.beta_min, self.beta - self.slope * k)
        return max(self.beta_min, self.beta * self.decay**k)


_EXPERT = Decision(source=ControlSource.BETA_EXPERT, labeled=True)
_POLICY = Decision(source=ControlSource.POLICY, labeled=True)


@register_strategy(DAggerConfig)
class DAggerStrategy(Strategy):
    def __init__(self, config: DAggerConfig, round_index: int, gate=None):
        super().__init__(config, round_index, gate)
        self.beta = config.beta_at(max(round_index, 1))
        self._rng = None
        self._step = 0
        self._current = None  # the block's decision, drawn at its first step

    def reset(self, rng):
        self._rng = rng
        self._step = 0

    def decide(self, policy_action, expert_action, signals=None):
        # One draw per block, always, so the random stream does not depend on the outcome of earlier draws.
        if self._step % self.config.block == 0:
            self._current = _EXPERT if self._rng.random() < self.beta else _POLICY
        self._step += 1
        return self._current

    def episode_params(self) -> dict:
        return {**self.config.params(), "beta_round": self.beta}
