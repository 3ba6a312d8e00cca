"""`ensemble_dagger`: EnsembleDAgger (Menda, Driggs-Campbell & Kochenderfer 2019, "EnsembleDAgger: A Bayesian
Approach to Safe Imitation Learning"; seed `000_726f246cfc7ab3a4.txt`).

The learner acts only while it is confident and close to the expert: doubt(s) ≤ χ and ‖π(s) − a*‖ ≤ τ (the
simulated operator sees both actions). Otherwise the expert acts and labels, step by step.

Doubt comes from `doubt` (`gating.doubt`: MC dropout by default; `estimator=ensemble` is the paper's, K policies on
bootstrap resamples, member 0 acting). Fit (`fit_gate`) on the aggregate's frames with the new policy:
χ = the (1 − `chi_rate`) quantile of doubt, or, with `chi_from_onsets`, HG-DAgger's rule (Kelly et al. 2019): the
mean of the last 25% of doubts at intervention onsets (falling back to the quantile while there are fewer than
`min_onsets`); τ = the (1 − `tau_rate`) quantile of the discrepancy on labelled frames. `gate_score` = doubt.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.doubt import DoubtSettings
from lerobot_dagger.gating.thresholds import auroc, upper_quantile
from lerobot_dagger.strategies.base import StrategyConfig, action_discrepancy, register_strategy, require
from lerobot_dagger.strategies.gated import GatedConfig, GatedStrategy, require_rate


@StrategyConfig.register_subclass("ensemble_dagger")
@dataclass
class EnsembleDAggerConfig(GatedConfig):
    doubt: DoubtSettings = field(default_factory=DoubtSettings)
    # χ's fit: fraction of the aggregate's frames whose doubt lies above χ.
    chi_rate: float = 0.1
    # χ from the doubt at intervention onsets (HG-DAgger's rule) instead of the quantile.
    chi_from_onsets: bool = False
    # chi_from_onsets: the fewest intervention onsets to fit χ from; fewer fall back to the quantile.
    min_onsets: int = 4
    # τ's fit: fraction of labelled frames whose discrepancy lies above τ.
    tau_rate: float = 0.1

    def validate(self) -> None:
        super().validate()
        require_rate(self.chi_rate, "chi_rate")
        require_rate(self.tau_rate, "tau_rate")
        require(isinstance(self.min_onsets, int) and self.min_onsets >= 1,
                f"strategy.min_onsets={self.min_onsets!r} is invalid; expected an integer >= 1")

    def fit_gate(self, frames, *, seed: int) -> GateBundle:
        doubt, d, labeled = frames.doubt, frames.discrepancy, frames.labeled
        tau = upper_quantile(d[labeled], self.tau_rate)
        chi, source = upper_quantile(doubt, self.chi_rate), "quantile"
        onsets = frames.intervention & ~np.r_[False, frames.intervention[:-1] & ~frames.last[:-1]]
        if self.chi_from_onsets and onsets.sum() >= self.min_onsets:
            at_onsets = doubt[onsets]
            chi, source = float(at_onsets[-max(1, len(at_onsets) // 4):].mean()), "onsets"
        metrics = {"frames": len(frames), "onsets": int(onsets.sum()), "chi_source": source,
                   "doubt_mean": float(np.mean(doubt)), "gated_fraction": float(np.mean((doubt > chi) | (d > tau))),
                   "doubt_auroc": auroc(doubt[labeled], d[labeled] > tau)}
        return GateBundle(self.type, frames.feature_keys, {"discrepancy": tau, "tau": tau, "chi": chi}, metrics)


@register_strategy(EnsembleDAggerConfig)
class EnsembleDAggerStrategy(GatedStrategy):
    def gate_decision(self, policy_action, expert_action, signals):
        doubt = signals.doubt
        far = action_discrepancy(self.learner_action(policy_action, signals), expert_action) > self.thresholds["tau"]
        if doubt > self.thresholds["chi"] or far:
            return self.expert(doubt)
        return self.learner(doubt)
