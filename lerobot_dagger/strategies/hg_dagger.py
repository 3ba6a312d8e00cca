"""`hg_dagger`: Human-Gated DAgger (Kelly et al. 2019) with a simulated operator.

The operator watches the learner and takes over when its proposal diverges from what the expert would do: the
gate signal is the L2 distance between the learner's and the expert's (14,) actions. It takes over after the
distance exceeded `threshold` for `window` consecutive steps, corrects for at least `min_takeover_steps`, and
hands back once the distance stayed below `release_threshold` for `release_window` steps. Only frames under
expert control are labels (`intervention=True`, `segment=RECOVERY`); the learner's frames keep its own actions.

A stalled learner (one that holds its pose where the expert would go on) differs from the expert's label by one
expert step only, far below `threshold`, so the operator above never takes over however long it waits; a person
would. With `stall_window` > 0 it also takes over once the distance has stayed above `stall_threshold` for
`stall_window` consecutive steps (a persistent disagreement, e.g. 0.05 for 1 s); `episode_stats` counts those
takeovers apart (`stall_takeovers`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot_dagger.schema import ControlSource, Segment
from lerobot_dagger.strategies.base import (
    Decision,
    Strategy,
    StrategyConfig,
    action_discrepancy,
    register_strategy,
    require,
)


@StrategyConfig.register_subclass("hg_dagger")
@dataclass
class HGDAggerConfig(StrategyConfig):
    # Take over when ||policy - expert|| (rad / normalized gripper) exceeds this for `window` steps.
    threshold: float = 0.3
    # Consecutive steps above `threshold` before the takeover.
    window: int = 3
    # Hand back when the distance stays below this for `release_window` steps (hysteresis: <= threshold).
    release_threshold: float = 0.1
    # Consecutive steps below `release_threshold` before the hand-back.
    release_window: int = 5
    # The fewest steps of a takeover before it may hand back.
    min_takeover_steps: int = 10
    # Also take over when the distance stayed above `stall_threshold` for this many consecutive steps (0: off).
    stall_window: int = 0
    # The persistent disagreement a stall is (rad / normalized gripper, < threshold); used when stall_window > 0.
    stall_threshold: float = 0.05

    def validate(self) -> None:
        require(
            math.isfinite(self.threshold) and self.threshold > 0,
            f"strategy.threshold must be > 0, got {self.threshold}",
        )
        require(
            0 < self.release_threshold <= self.threshold,
            f"strategy.release_threshold must be in (0, threshold={self.threshold}], got {self.release_threshold}",
        )
        for name in ("window", "release_window"):
            require(getattr(self, name) >= 1, f"strategy.{name} must be >= 1, got {getattr(self, name)}")
        require(
            self.min_takeover_steps >= 0, f"strategy.min_takeover_steps must be >= 0, got {self.min_takeover_steps}"
        )
        require(
            isinstance(self.stall_window, int) and self.stall_window >= 0,
            f"strategy.stall_window must be an integer >= 0 (0: off), got {self.stall_window}",
        )
        require(
            self.stall_window == 0 or 0 < self.stall_threshold < self.threshold,
            f"strategy.stall_threshold must be in (0, threshold={self.threshold}), got {self.stall_threshold}",
        )


@register_strategy(HGDAggerConfig)
class HGDAggerStrategy(Strategy):
    config: HGDAggerConfig

    def reset(self, rng):
        self.expert_in_control = False
        self._above = 0
        self._lingering = 0
        self._below = 0
        self._takeover_steps = 0
        self._stall_takeovers = 0

    def decide(self, policy_action, expert_action, signals=None):
        cfg = self.config
        score = action_discrepancy(policy_action, expert_action)
        if not self.expert_in_control:
            self._above = self._above + 1 if score > cfg.threshold else 0
            self._lingering = self._lingering + 1 if score > cfg.stall_threshold else 0
            stalled = 0 < cfg.stall_window <= self._lingering
            if self._above >= cfg.window or stalled:
                self._stall_takeovers += int(self._above < cfg.window)
                self.expert_in_control, self._takeover_steps, self._below = True, 0, 0
        else:
            self._takeover_steps += 1
            self._below = self._below + 1 if score < cfg.release_threshold else 0
            if self._takeover_steps >= cfg.min_takeover_steps and self._below >= cfg.release_window:
                self.expert_in_control, self._above, self._lingering = False, 0, 0
        if self.expert_in_control:
            return Decision(
                ControlSource.EXPERT, labeled=True, intervention=True, gate_score=score, segment=Segment.RECOVERY
            )
        return Decision(ControlSource.POLICY, labeled=False, gate_score=score)

    def episode_params(self) -> dict:
        """The config's params; without the stall rule's two while it is off (not a threshold in force)."""
        params = self.config.params()
        if not self.config.stall_window:
            params = {k: v for k, v in params.items() if not k.startswith("stall_")}
        return params

    def episode_stats(self) -> dict:
        """`stall_takeovers`: the episode's takeovers that the stall rule made (only with `stall_window` > 0)."""
        return {"stall_takeovers": self._stall_takeovers} if self.config.stall_window else {}
