"""What the label-budget strategies share: the learner rolls out alone, and afterwards chosen states are labelled.

A query strategy (`stagger`, `lazy_dagger_query`) never lets the expert act or label during the rollout
(`online_expert` False): every frame is the learner's, with its simulator state saved (`state_queries`). After the
round's rollouts, `select(scores, eligible, rng, span)` names the states to label among the eligible ones (those
the expert can recover, `state_queries.recoverable`; no two within `span` frames of one episode, so no two queries'
chunks overlap); each becomes a short episode of the round: the expert's `chunk_steps` actions
from that state (`label="chunk"`, so a chunking policy trains on a whole chunk of targets; `chunk_steps` None = the
checkpoint's `chunk_size`) or its one label (`label="frame"`, the chunk's other targets are padding),
`segment=CORRECTION`, with `extra.query_of` naming the source episode and frame; with `release_threshold` a chunk
query goes on until the round's policy agrees with the expert again (`rollout.LearnerAgreement`). Cost
(`config.CostSettings`): the queried state costs `state_query`, each further frame of its chunk the trajectory
factor.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from lerobot_dagger.schema import ControlSource
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, require

LABELS = ("chunk", "frame")


@dataclass
class QueryConfig(StrategyConfig, abc.ABC):
    """Base of the label-budget strategies' configs (not registered itself)."""

    # "chunk": the expert's action chunk from the queried state; "frame": its single label.
    label: str = "chunk"
    # Expert steps recorded per query with label="chunk"; None = the policy checkpoint's chunk_size.
    chunk_steps: int | None = None
    # With label="chunk": go on past `chunk_steps` until the round's policy agrees with the expert again (its fresh
    # action within this L2 distance of the label for `release_window` steps in a row; HG-DAgger's release,
    # `rollout.LearnerAgreement`), `max_query_steps` at most. None: a query is `chunk_steps` long.
    release_threshold: float | None = None
    # Steps in a row the round's policy must agree before a released query ends.
    release_window: int = 5
    # The most expert steps of a released query.
    max_query_steps: int = 200

    @property
    def online_expert(self) -> bool:
        return False

    def validate(self) -> None:
        require(self.label in LABELS, f"strategy.label={self.label!r} is invalid; expected one of {list(LABELS)}")
        require(self.chunk_steps is None or (isinstance(self.chunk_steps, int) and self.chunk_steps >= 1),
                f"strategy.chunk_steps={self.chunk_steps!r} is invalid; expected None or an integer >= 1")
        require(self.release_threshold is None or (isinstance(self.release_threshold, (int, float))
                                                    and self.release_threshold > 0),
                f"strategy.release_threshold={self.release_threshold!r} is invalid; expected None or a distance > 0")
        require(self.release_threshold is None or self.label == "chunk",
                f"strategy.release_threshold={self.release_threshold!r} needs label='chunk' (a single-frame label "
                f"has nothing to go on with), got label={self.label!r}")
        for name in ("release_window", "max_query_steps"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1,
                    f"strategy.{name}={value!r} is invalid; expected an integer >= 1")

    def steps_per_query(self, chunk_size: int) -> int:
        return 1 if self.label == "frame" else self.chunk_steps or chunk_size

    @abc.abstractmethod
    def select(self, scores: list[np.ndarray], eligible: list[np.ndarray], rng: np.random.Generator,
               span: int) -> list[tuple[int, int]]:
        """(episode position, frame) of the states to label, from the round's per-frame `gate_score`s (one (T_i,)
        array per rollout episode, in seed order), only where `eligible` ((T_i,) bool each) is True; `span` =
        `steps_per_query`, the frames each query labels."""


class QueryStrategy(Strategy):
    """The learner acts at every step; `gate_score` is the doubt when the strategy has a doubt estimator."""

    def reset(self, rng):
        pass

    def decide(self, policy_action, expert_action, signals=None):
        score = signals.doubt if signals is not None else float("nan")
        return Decision(ControlSource.POLICY, labeled=False, gate_score=score)
