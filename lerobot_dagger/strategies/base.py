"""What a DAgger-family strategy is: per step, decide who acts, what is a label, and the gate signal.

A strategy sees, at every control step of a rollout, the learner's proposal and the expert's label for the
current state (in simulation the expert labels any state for ~1 ms), plus its own gate state. It returns a
`Decision`; the collection loop executes it and the recorder stores it with the frame. Strategies never touch
the env, the policy or the dataset, so each is a small, testable state machine.

One registry: every strategy is a `StrategyConfig` subclass registered by name with
`@StrategyConfig.register_subclass("name")` and bound to its implementation with `@register_strategy(Config)`.
Adding a strategy is one file plus those two decorators.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field

import draccus
import numpy as np

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.schema import ControlSource, Segment


@dataclass(frozen=True)
class Decision:
    """The outcome of one step.

    Attributes:
        source: who produces the executed action.
        labeled: the frame's training label (`action`) is an expert label: `label` where the strategy gives one,
            else the expert's action (not labeled: the executed action).
        intervention: the expert/human intervened at this step (LeRobot's `intervention` flag): it took over, or
            (`cr_dagger`) it corrected the learner's action.
        gate_score: the strategy's gate signal for this step (NaN if it has none).
        segment: where the frame lies relative to an intervention.
        label: (14,) the label where it is not the expert's own action (`cr_dagger`: the learner's action plus the
            expert's bounded push); None otherwise.
    """

    source: ControlSource
    labeled: bool
    intervention: bool = False
    gate_score: float = float("nan")
    segment: Segment = Segment.NONE
    label: np.ndarray | None = field(default=None, compare=False)

    @property
    def expert_acts(self) -> bool:
        return self.source in (ControlSource.EXPERT, ControlSource.HUMAN, ControlSource.BETA_EXPERT)


@dataclass
class StrategyConfig(draccus.ChoiceRegistry, abc.ABC):
    """Base of strategy configs (`--strategy.type=<name>`)."""

    @property
    def type(self) -> str:
        return self.get_choice_name(self.__class__)

    @property
    def needs_policy(self) -> bool:
        """Whether rollouts need a learner (False only for pure expert demonstrations)."""
        return True

    @property
    def needs_signals(self) -> bool:
        """Whether `decide` reads `StepSignals` (strategies with a learned gate)."""
        return False

    @property
    def online_expert(self) -> bool:
        """Whether the expert labels every state during the rollout (False for the label-budget strategies: the
        learner rolls out alone and chosen states are labelled afterwards from saved simulator states)."""
        return True

    @property
    def doubt_settings(self):
        """The doubt estimator (`gating.doubt.DoubtSettings`) whose value the rollout puts in `StepSignals`: the
        config's `doubt` field where it has one, else None."""
        return getattr(self, "doubt", None)

    @property
    def episodes_independent(self) -> bool:
        """False when an episode depends on the earlier ones of its round (online threshold refits): such rounds
        are collected in one process, in seed order."""
        return True

    def params(self) -> dict:
        """The strategy's parameters as plain values, stored with every episode."""
        return {"type": self.type, **dataclasses.asdict(self)}

    def validate(self) -> None:
        """Raise `ConfigError` naming any invalid field."""


@dataclass(frozen=True)
class StepSignals:
    """What a gated strategy reads besides the two actions (computed by the rollout only when it asks).

    Attributes:
        features: (F,) float32 gate input, the observation's `GateBundle.feature_keys` concatenated.
        doubt: the learner's doubt at this state (`gating.doubt`), NaN when the strategy uses none.
        fresh_action: (14,) the first action of a chunk the learner would plan at this state, what it executes on
            taking control (the proposal may be a queued action planned steps earlier); None where not computed.
    """

    features: np.ndarray | None
    doubt: float = float("nan")
    fresh_action: np.ndarray | None = None


class Strategy(abc.ABC):
    """A strategy instance for one round. `reset` starts an episode; `decide` is called once per step.

    `gate` is the round's `gating.bundle.GateBundle` for strategies with a learned gate (None for the others).
    """

    def __init__(self, config: StrategyConfig, round_index: int, gate=None):
        config.validate()
        self.config = config
        self.round_index = round_index
        self.gate = gate

    @abc.abstractmethod
    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode; all randomness of the episode comes from `rng`."""

    @abc.abstractmethod
    def decide(
        self, policy_action: np.ndarray | None, expert_action: np.ndarray, signals: StepSignals | None = None
    ) -> Decision:
        """Decide the current step from the learner's proposal (None without a learner), the expert label and, for
        gated strategies, the step's `signals`."""

    def execute(self, decision: Decision, policy_action: np.ndarray | None, expert_action: np.ndarray) -> np.ndarray:
        """The action sent to the env for `decision`: the expert's if it acts, else the learner's proposal."""
        return expert_action if decision.expert_acts else policy_action

    def episode_params(self) -> dict:
        """Parameters in force for this round (e.g. the scheduled β), stored with each episode."""
        return self.config.params()

    def episode_stats(self) -> dict:
        """The strategy's own per-episode counters (stored in the episode table's `extra`), read after an episode."""
        return {}


_IMPLEMENTATIONS: dict[type[StrategyConfig], type[Strategy]] = {}


def register_strategy(config_cls: type[StrategyConfig]):
    """Class decorator binding a `Strategy` implementation to its config class (duplicates are refused)."""

    def wrap(cls: type[Strategy]) -> type[Strategy]:
        if config_cls in _IMPLEMENTATIONS:
            raise ValueError(f"{config_cls.__name__} already has a strategy: {_IMPLEMENTATIONS[config_cls].__name__}")
        _IMPLEMENTATIONS[config_cls] = cls
        return cls

    return wrap


def make_strategy(config: StrategyConfig, round_index: int, gate=None) -> Strategy:
    """The strategy of `config` for round `round_index` (1-based for corrective rounds, 0 for demos), with the
    round's gate bundle for gated strategies."""
    if type(config) not in _IMPLEMENTATIONS:
        raise ConfigError(
            f"No strategy implementation for {type(config).__name__}; known: "
                f"{sorted(StrategyConfig.get_known_choices())}"
        )
    return _IMPLEMENTATIONS[type(config)](config, round_index, gate)


def strategy_from_spec(spec: str, preset: StrategyConfig | None = None) -> StrategyConfig:
    """A strategy config from `name` or `name:field=value,field=value` (the benchmarks' short form).

    `preset`: a config's own strategy; it is kept when `spec` names its type without options (its fields belong
    to that preset), else the named type's class defaults with the options apply."""
    name, _, options = spec.partition(":")
    known = sorted(StrategyConfig.get_known_choices())
    if name not in known:
        raise ConfigError(f"Unknown strategy {name!r} in {spec!r}; expected one of {known}")
    if preset is not None and preset.type == name and not options:
        return preset
    return draccus.parse(StrategyConfig.get_choice_class(name), config_path=None,
                         args=[f"--{kv}" for kv in options.split(",") if kv])


def action_discrepancy(policy_action: np.ndarray, expert_action: np.ndarray) -> float:
    """L2 distance between two (14,) actions (rad for joints, normalized opening for grippers)."""
    return float(np.linalg.norm(np.asarray(policy_action, np.float64) - np.asarray(expert_action, np.float64)))


def require(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)
