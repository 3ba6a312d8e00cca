"""`lazy_dagger_query`: LazyDAgger's query-selection form (Haridas et al. 2023, "DADAgger"; seed
`002_75b61c2f49d3304d.txt`, where it is LazyDAgger's first form).

The learner rolls out alone; at every visited state its doubt U(s) is computed from M dropout passes
(`gating.doubt`, `doubt.passes`; `gate_score` = U(s)). After the round's rollouts ⌈`fraction` · N⌉ of the round's N
visited states' worth of labels are asked for: with `label="frame"` the ⌈`fraction` · N⌉ states of highest doubt,
with `label="chunk"` (a query labels the expert's `chunk_steps` steps from its state) ⌈⌈`fraction` · N⌉ /
chunk_steps⌉ states of highest doubt whose chunks do not overlap (`state_queries.select_top`); or as many drawn
uniformly (`selection="random"`, the control the paper compares against). `selection="doubt_onset"` labels the same
doubtful states but queries each stretch of them from its first frame (`state_queries.select_onsets`): in the
study the highest doubt comes after the learner has already lost the cube, so top-doubt chunks teach re-grasps at
states the next policy should not reach (README, "lazy_dagger_query against its random control"). Without the
no-overlap rule a doubtful stretch of frames would be labelled chunk_steps times over, swamping the aggregate (20×
the round's frames at α = 0.2 and 20-step chunks). States the expert cannot recover (an object out of the arms'
reach) are never queried (`state_queries.recoverable`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger.gating.doubt import DoubtSettings
from lerobot_dagger.state_queries import query_count, select_onsets, select_top, select_uniform
from lerobot_dagger.strategies.base import StrategyConfig, register_strategy, require
from lerobot_dagger.strategies.queries import QueryConfig, QueryStrategy

SELECTIONS = ("doubt", "doubt_onset", "random")


@StrategyConfig.register_subclass("lazy_dagger_query")
@dataclass
class LazyDAggerQueryConfig(QueryConfig):
    # α: the fraction of the round's visited states that are labelled, in (0, 1].
    fraction: float = 0.2
    # "doubt": the states of highest MC-dropout doubt; "doubt_onset": the same doubtful states, each stretch of them
    # queried from where it starts (`state_queries.select_onsets`); "random": as many drawn uniformly (the control).
    selection: str = "doubt"
    doubt: DoubtSettings = field(default_factory=DoubtSettings)

    @property
    def needs_signals(self) -> bool:
        return True

    def validate(self) -> None:
        super().validate()
        self.doubt.validate()
        require(isinstance(self.fraction, (int, float)) and 0 < self.fraction <= 1,
                f"strategy.fraction={self.fraction!r} is invalid; expected a fraction in (0, 1]")
        require(self.selection in SELECTIONS,
                f"strategy.selection={self.selection!r} is invalid; expected one of {list(SELECTIONS)}")
        require(self.doubt.estimator == "mc_dropout", f"strategy.doubt.estimator={self.doubt.estimator!r} is not "
                "supported here; expected 'mc_dropout' (the ensemble's members are trained for gated strategies)")

    def select(self, scores, eligible, rng, span):
        if self.selection != "random":
            masked = [np.where(e, s, np.nan) for s, e in zip(scores, eligible, strict=True)]
            pick = select_top if self.selection == "doubt" else select_onsets
            return pick(masked, self.fraction, span)
        return select_uniform(eligible, query_count(sum(len(s) for s in scores), self.fraction, span), rng, span)


@register_strategy(LazyDAggerQueryConfig)
class LazyDAggerQueryStrategy(QueryStrategy):
    pass
