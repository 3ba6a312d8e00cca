"""`lazy_dagger`: LazyDAgger, context-switching form (Hoque et al. 2021, "LazyDAgger: Reducing Context Switching
in Interactive Imitation Learning"; seed `002_75b61c2f49d3304d.txt`).

SafeDAgger's discrepancy classifier with hysteresis: the expert takes over when the classifier predicts a
discrepancy above τ_sup (P(unsafe) > `decision`); it hands back only when the *actual* discrepancy ‖π(s) − a*‖
falls below τ_auto < τ_sup. While the expert supervises, its executed arm-joint targets get Gaussian noise σ
(`noise_std`, rad; grippers untouched), widening the states the labels cover; the stored labels are clean.

Fit (`fit_gate`): τ_sup is the (1 − `unsafe_fraction`) quantile of the new policy's discrepancy on the aggregate's
labelled frames (out-of-sample with `cross_fit.folds`, `gating.frames`), unless set (`tau_sup`); τ_auto =
`auto_ratio` · τ_sup unless set (`tau_auto`). The thresholds here are L2 distances; the reference code's relative
τ_auto of 0.25 applies to squared distances, i.e. 0.5 in these units (the default). `gate_score` = P(unsafe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.fit import fit_discrepancy_classifier
from lerobot_dagger.schema import ARM_JOINT_DIMS
from lerobot_dagger.strategies.base import StrategyConfig, action_discrepancy, register_strategy, require
from lerobot_dagger.strategies.gated import GatedConfig, GatedStrategy, classifier_score, require_rate


@StrategyConfig.register_subclass("lazy_dagger")
@dataclass
class LazyDAggerConfig(GatedConfig):
    # τ_sup's fit: fraction of labelled frames above it (ignored when `tau_sup` is set).
    unsafe_fraction: float = 0.2
    # τ_auto = auto_ratio · τ_sup (ignored when `tau_auto` is set); 0.5 = the reference's 0.25 on squared distances.
    auto_ratio: float = 0.5
    # Fixed thresholds instead of the fit (L2 over the 14 action dims); None = fit from data.
    tau_sup: float | None = None
    # Fixed hand-back threshold (< tau_sup); None = auto_ratio · τ_sup.
    tau_auto: float | None = None
    # The classifier's P(discrepancy > τ_sup) above which the expert takes over.
    decision: float = 0.5
    # Std (rad) of the Gaussian noise on the expert's executed arm joints while it supervises.
    noise_std: float = 0.01

    def validate(self) -> None:
        super().validate()
        require_rate(self.unsafe_fraction, "unsafe_fraction")
        require_rate(self.auto_ratio, "auto_ratio")
        require_rate(self.decision, "decision")
        require(math.isfinite(self.noise_std) and self.noise_std >= 0,
                f"strategy.noise_std={self.noise_std!r} is invalid; expected a finite value >= 0 (rad)")
        for name in ("tau_sup", "tau_auto"):
            value = getattr(self, name)
            require(value is None or (math.isfinite(value) and value > 0),
                    f"strategy.{name}={value!r} is invalid; expected None (fit) or a number > 0")
        if self.tau_sup is not None and self.tau_auto is not None:
            require(self.tau_auto < self.tau_sup, f"strategy.tau_auto={self.tau_auto!r} is invalid; expected a value "
                                                  f"below tau_sup={self.tau_sup!r} (the hysteresis band)")

    def fit_gate(self, frames, *, seed: int) -> GateBundle:
        clf, tau_sup, metrics = fit_discrepancy_classifier(frames, self.unsafe_fraction, self.gate_net, seed=seed,
                                                           tau=self.tau_sup)
        tau_auto = self.tau_auto if self.tau_auto is not None else self.auto_ratio * tau_sup
        require(tau_auto < tau_sup, f"strategy.tau_auto={tau_auto!r} is invalid; expected a value below "
                                    f"tau_sup={tau_sup!r}")
        thresholds = {"discrepancy": tau_sup, "tau_sup": tau_sup, "tau_auto": tau_auto}
        return GateBundle(self.type, frames.feature_keys, thresholds, metrics, {"classifier": clf})


@register_strategy(LazyDAggerConfig)
class LazyDAggerStrategy(GatedStrategy):
    def gate_decision(self, policy_action, expert_action, signals):
        p = classifier_score(self.gate, signals.features)
        if self.expert_in_control:
            gap = action_discrepancy(self.learner_action(policy_action, signals), expert_action)
            return self.learner(p) if gap < self.thresholds["tau_auto"] else self.expert(p)
        return self.expert(p) if p > self.config.decision else self.learner(p)

    def execute(self, decision, policy_action, expert_action):
        if not decision.expert_acts or self.config.noise_std == 0:
            return super().execute(decision, policy_action, expert_action)
        executed = np.array(expert_action, dtype=np.float64)
        executed[ARM_JOINT_DIMS] += self.rng.normal(0.0, self.config.noise_std, size=len(ARM_JOINT_DIMS))
        return executed.astype(np.asarray(expert_action).dtype)
