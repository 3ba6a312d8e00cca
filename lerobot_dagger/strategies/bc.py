"""`bc`: behaviour cloning — every episode is an expert demonstration (the baseline at an equal label budget)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_dagger.schema import ControlSource
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, register_strategy


@StrategyConfig.register_subclass("bc")
@dataclass
class BCConfig(StrategyConfig):
    """More expert demonstrations per round; the learner never acts."""

    @property
    def needs_policy(self) -> bool:
        return False


_DEMO = Decision(source=ControlSource.EXPERT, labeled=True)


@register_strategy(BCConfig)
class BCStrategy(Strategy):
    def reset(self, rng):
        pass

    def decide(self, policy_action, expert_action):
        return _DEMO
