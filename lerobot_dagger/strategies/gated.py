"""What the gated strategies share: a gate fit from the aggregate after every round, and the takeover bookkeeping.

A gated strategy (`ensemble_dagger`, `safe_dagger`, `lazy_dagger`, `thrifty_dagger`) decides at each step from a
learned gate instead of (only) the action discrepancy a human sees. Its config implements `fit_gate(frames, seed)`:
after round r's policy is trained, the loop (`gate_training`) hands it the aggregate's frames with the new
policy's proposals (and doubts, `gating.doubt`) and saves the returned `GateBundle` next to the checkpoint; round
r + 1's strategy instances get it. Every threshold is fit there, from data; each config names its fit's
parameters. The discrepancies they are fit on are the new policy's on its own training frames, or with
`cross_fit.folds` ≥ 2 those of policies that did not train on the frame (`gating.frames`), the regime the policy
acts in on the states it visits. Each bundle also stores `thresholds["discrepancy"]`: the discrepancy above which
a state counts as one the learner gets wrong, the ground truth of the gate's per-round accuracy / AUROC.

A takeover lasts at least `min_takeover_steps` steps whatever the gate says meanwhile (0, the default, is the
papers' rules: SafeDAgger hands back at the first safe step, LazyDAgger once the learner agrees): a takeover cut
after a step or two labels the state where the learner went wrong but not the recovery after it (at a premature
grasp, the expert's "stay open" without its closing a few steps later), which is what a chunking policy needs.
With `release_window` W > 0 the gate may hand back only after the learner's own action has stayed within the
gate's discrepancy threshold (`thresholds["discrepancy"]`) of the expert's for W consecutive steps of the takeover
(HG-DAgger's release, Kelly et al. 2019: the operator lets go once it has seen the learner agree for a moment). A
chunking policy's first action can agree while the rest of its chunk would repeat the error (re-close a gripper
the expert just opened); a window as long as the executed chunk makes the agreement hold over what it would run.

Frames under the expert because the gate fired are interventions (`intervention=True`, `segment=RECOVERY`) and
labels; the learner's frames keep its own actions (as `hg_dagger`). `gate_score` holds each strategy's gate
signal (its docstring says which). While the expert is in control, the learner's action compared with the expert's
is the first action of a chunk it would plan at the state (`StepSignals.fresh_action`, what it executes on taking
back control, and what the gates are fit on), not a queued action planned steps before the takeover.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger.gating.frames import CrossFitSettings
from lerobot_dagger.gating.networks import GateNetSettings
from lerobot_dagger.schema import ControlSource, Segment
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, action_discrepancy, require


def require_rate(value, name: str) -> None:
    ok = isinstance(value, (int, float)) and math.isfinite(value) and 0 < value < 1
    require(ok, f"strategy.{name}={value!r} is invalid; expected a fraction in (0, 1)")


@dataclass
class GatedConfig(StrategyConfig, abc.ABC):
    """Base of the gated strategies' configs (not registered itself)."""

    # The gate network and its training (strategies without one ignore it).
    gate_net: GateNetSettings = field(default_factory=GateNetSettings)
    # Where the fit's discrepancies come from: in-sample (folds=0) or cross-fitted fold policies.
    cross_fit: CrossFitSettings = field(default_factory=CrossFitSettings)
    # Steps the expert keeps control after a takeover before the gate may hand back (0 = the strategy's own rule).
    min_takeover_steps: int = 0
    # Steps in a row the learner must agree (within thresholds["discrepancy"]) before a hand-back (0 = no such rule).
    release_window: int = 0

    @property
    def needs_signals(self) -> bool:
        return True

    def validate(self) -> None:
        self.gate_net.validate()
        self.cross_fit.validate()
        for name in ("min_takeover_steps", "release_window"):
            m = getattr(self, name)
            require(isinstance(m, int) and not isinstance(m, bool) and m >= 0,
                    f"strategy.{name}={m!r} is invalid; expected an integer >= 0 (steps)")
        if self.doubt_settings is not None:
            self.doubt_settings.validate()

    @abc.abstractmethod
    def fit_gate(self, frames, *, seed: int):
        """The `GateBundle` of the policy behind `frames` (a `gating.frames.FrameSet`), fit from them."""


class GatedStrategy(Strategy):
    """Runtime base: counts gated steps and switches, holds takeovers (`min_takeover_steps`, `release_window`);
    subclasses implement `gate_decision` and call `expert()` / `learner()` there."""

    def __init__(self, config: GatedConfig, round_index: int, gate=None):
        super().__init__(config, round_index, gate)
        require(gate is not None, f"strategy {config.type!r} needs the gate fit after the previous round "
                                  f"(round {round_index - 1}); none was given")
        require(gate.strategy == config.type, f"strategy {config.type!r} got a gate fit by {gate.strategy!r}")
        self.thresholds = dict(gate.thresholds)

    def reset(self, rng):
        self.rng = rng
        self.expert_in_control = False
        self.takeover_steps = 0
        self.agreeing_steps = 0
        self.stats = {"steps": 0, "steps_gated": 0, "switches_to_expert": 0, "switches_back": 0}

    def decide(self, policy_action, expert_action, signals=None):
        """Count the takeover's agreeing steps (for `release_window`), then the strategy's own `gate_decision`."""
        if self.expert_in_control and self.config.release_window:
            gap = action_discrepancy(self.learner_action(policy_action, signals), expert_action)
            self.agreeing_steps = self.agreeing_steps + 1 if gap <= self.thresholds["discrepancy"] else 0
        return self.gate_decision(policy_action, expert_action, signals)

    @abc.abstractmethod
    def gate_decision(self, policy_action, expert_action, signals) -> Decision:
        """The strategy's rule for this step: `self.expert(score)` or `self.learner(score)`."""

    def learner_action(self, policy_action, signals) -> np.ndarray:
        """The learner's action to compare with the expert's: its proposal while it acts, else the fresh one."""
        if self.expert_in_control and signals is not None and signals.fresh_action is not None:
            return signals.fresh_action
        return policy_action

    def expert(self, score: float, reason: str | None = None) -> Decision:
        """The expert acts and labels (the gate fired or holds); `reason` names the trigger on a switch."""
        self.stats["steps"] += 1
        self.stats["steps_gated"] += 1
        if not self.expert_in_control:
            self.stats["switches_to_expert"] += 1
            self.takeover_steps = 0
            self.agreeing_steps = 0
            if reason is not None:
                self.stats[f"switches_to_{reason}"] = self.stats.get(f"switches_to_{reason}", 0) + 1
        self.expert_in_control = True
        self.takeover_steps += 1
        return Decision(ControlSource.EXPERT, labeled=True, intervention=True, gate_score=score,
                        segment=Segment.RECOVERY)

    def learner(self, score: float) -> Decision:
        """The learner acts, unless the current takeover is younger than `min_takeover_steps` or the learner has
        agreed for fewer than `release_window` steps in a row: then the expert holds."""
        held = (self.takeover_steps < self.config.min_takeover_steps
                or self.agreeing_steps < self.config.release_window)
        if self.expert_in_control and held:
            return self.expert(score)
        self.stats["steps"] += 1
        if self.expert_in_control:
            self.stats["switches_back"] += 1
        self.expert_in_control = False
        return Decision(ControlSource.POLICY, labeled=False, gate_score=score)

    def episode_params(self) -> dict:
        return {**self.config.params(), "thresholds": self.thresholds}

    def episode_stats(self) -> dict:
        return dict(self.stats)


def classifier_score(gate, features: np.ndarray) -> float:
    """P(unsafe) of the bundle's classifier at one state."""
    from lerobot_dagger.gating.networks import predict

    return float(predict(gate.nets["classifier"], features[None])[0])
