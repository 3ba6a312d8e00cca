"""`stagger`: state-wise DAgger (Sekhari et al. 2024, "Interactive and Hybrid Imitation Learning: Provably Beating
Behavior Cloning"; seed `001_fc02a16ef8b498f5.txt`).

Per rollout of the current policy, one state is drawn uniformly from its visitation and labelled by the expert
(`queries`, default 1; several are drawn so that their chunks do not overlap, `state_queries.select_uniform`). The
policy is retrained after every round, i.e. every `episodes_per_round` queries, not after each one: retraining ACT
costs minutes on CPU while a query costs milliseconds, and the loop's rounds are that batching (the presets' 10
rollouts per round: retrain every 10 queries). With the loop's round-0 expert demonstrations (BC first), this is
Warm-Stagger (`warm_stagger`, the same strategy under the name the paper uses for it); Stagger without any offline
demonstrations is not offered (the loop always starts from round-0 demos).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_dagger.state_queries import select_uniform
from lerobot_dagger.strategies.base import StrategyConfig, register_strategy, require
from lerobot_dagger.strategies.queries import QueryConfig, QueryStrategy


@StrategyConfig.register_subclass("stagger")
@dataclass
class StaggerConfig(QueryConfig):
    # States labelled per rollout, drawn uniformly from its frames.
    queries: int = 1

    def validate(self) -> None:
        super().validate()
        require(isinstance(self.queries, int) and self.queries >= 1,
                f"strategy.queries={self.queries!r} is invalid; expected an integer >= 1")

    def select(self, scores, eligible, rng, span):
        picks = []
        for i, e in enumerate(eligible):
            picks += [(i, frame) for _, frame in select_uniform([e], self.queries, rng, span)]
        return picks


@StrategyConfig.register_subclass("warm_stagger")
@dataclass
class WarmStaggerConfig(StaggerConfig):
    """Stagger after BC on the round-0 demonstrations (what `stagger` is in this loop; the paper's name)."""


@register_strategy(StaggerConfig)
class StaggerStrategy(QueryStrategy):
    pass


@register_strategy(WarmStaggerConfig)
class WarmStaggerStrategy(QueryStrategy):
    pass
