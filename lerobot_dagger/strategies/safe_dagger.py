"""`safe_dagger`: SafeDAgger (Zhang & Cho 2017, "Query-Efficient Imitation Learning for End-to-End Simulated
Driving"; seed `000_726f246cfc7ab3a4.txt`).

A safety classifier predicts, from the state alone, whether the learner's action is off: ‖π(s) − π*(s)‖ > τ.
Wherever it says unsafe (P(unsafe) > `decision`) the expert acts and labels; elsewhere the learner acts. No
hysteresis: control follows the classifier step by step (LazyDAgger's comparison point for context switches).

Fit after every round (`fit_gate`): τ is the (1 − `unsafe_fraction`) quantile of the new policy's discrepancy on the
aggregate's labelled frames (out-of-sample with `cross_fit.folds`, `gating.frames`; LazyDAgger's code labels about
20% of the data unsafe); the classifier is an MLP (`gate_net`) trained on those frames with class-balanced BCE.
`gate_score` = P(unsafe).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.fit import fit_discrepancy_classifier
from lerobot_dagger.strategies.base import StrategyConfig, register_strategy
from lerobot_dagger.strategies.gated import GatedConfig, GatedStrategy, classifier_score, require_rate


@StrategyConfig.register_subclass("safe_dagger")
@dataclass
class SafeDAggerConfig(GatedConfig):
    # Fraction of the aggregate's labelled frames whose discrepancy lies above τ (the classifier's positives).
    unsafe_fraction: float = 0.2
    # The expert takes over where P(unsafe) exceeds this.
    decision: float = 0.5

    def validate(self) -> None:
        super().validate()
        require_rate(self.unsafe_fraction, "unsafe_fraction")
        require_rate(self.decision, "decision")

    def fit_gate(self, frames, *, seed: int) -> GateBundle:
        clf, tau, metrics = fit_discrepancy_classifier(frames, self.unsafe_fraction, self.gate_net, seed=seed)
        return GateBundle(self.type, frames.feature_keys, {"discrepancy": tau, "tau": tau}, metrics,
                          {"classifier": clf})


@register_strategy(SafeDAggerConfig)
class SafeDAggerStrategy(GatedStrategy):
    def gate_decision(self, policy_action, expert_action, signals):
        p = classifier_score(self.gate, signals.features)
        return self.expert(p) if p > self.config.decision else self.learner(p)
