"""`thrifty_dagger`: ThriftyDAgger (Hoque et al. 2021, "ThriftyDAgger: Budget-Aware Novelty and Risk Gating for
Interactive Imitation Learning"; seed `000_726f246cfc7ab3a4.txt`).

Two gates on the learner's steps: novelty = doubt(s) (`gating.doubt`) and risk = 1 − Q(s, π(s)), with Q a success
estimate (twin sigmoid heads, `gating.networks.TwinQ`) trained by TD on the collected episodes, demonstrations
included (reward 1 on the last frame of a successful episode, γ = `gamma`, Polyak-averaged target). The learner
asks for help when novelty > δ (a switch "to novelty") or else risk > β_risk (a switch "to risk"). The expert hands
back once the learner agrees with it, ‖π(s) − a*‖² below the mean squared discrepancy on the training frames, and
risk ≤ β_back.

Thresholds: fit on the aggregate after each round as the (1 − α) quantiles of novelty and risk (α = `alpha`, the
target intervention rate) and β_back as the median risk; then, with `refit`, after every episode δ and β_risk are
refit to the (1 − α) quantiles of the novelty and risk seen at the round's learner-controlled steps so far (the
reference refits on the robot-controlled states). So a round's episodes depend on the earlier ones: it is collected
in one process, in seed order. `gate_score` = novelty. Reference defaults: K = 5 ensemble members, α = 0.01; the
CPU presets use MC dropout (see the README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.doubt import DoubtSettings
from lerobot_dagger.gating.fit import fit_success_q
from lerobot_dagger.gating.networks import predict
from lerobot_dagger.gating.thresholds import OnlineQuantile, upper_quantile
from lerobot_dagger.strategies.base import StrategyConfig, register_strategy, require
from lerobot_dagger.strategies.gated import GatedConfig, GatedStrategy, require_rate


@StrategyConfig.register_subclass("thrifty_dagger")
@dataclass
class ThriftyDAggerConfig(GatedConfig):
    doubt: DoubtSettings = field(default_factory=DoubtSettings)
    # Target intervention rate α of both switches' quantile fits.
    alpha: float = 0.01
    # Refit δ and β_risk after every episode (the paper's online form); False keeps the round's offline fit.
    refit: bool = True
    # Discount of the success-Q's Bellman targets.
    gamma: float = 0.9999
    # Polyak averaging factor of the success-Q's target network.
    polyak: float = 0.995

    @property
    def episodes_independent(self) -> bool:
        return not self.refit

    def validate(self) -> None:
        super().validate()
        require_rate(self.alpha, "alpha")
        for name in ("gamma", "polyak"):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and 0 < value < 1,
                    f"strategy.{name}={value!r} is invalid; expected a number in (0, 1)")

    def fit_gate(self, frames, *, seed: int) -> GateBundle:
        q, risk, metrics = fit_success_q(frames, self.gate_net, gamma=self.gamma, polyak=self.polyak, seed=seed)
        d2 = frames.discrepancy[frames.labeled] ** 2
        thresholds = {
            "delta": upper_quantile(frames.doubt, self.alpha), "beta_risk": upper_quantile(risk, self.alpha),
            "beta_back": float(np.median(risk)), "agree_sq": float(d2.mean()),
            "discrepancy": float(math.sqrt(d2.mean())),
        }
        metrics |= {"novelty_mean": float(np.mean(frames.doubt)), "risk_mean": float(np.mean(risk))}
        return GateBundle(self.type, frames.feature_keys, thresholds, metrics, {"q": q})


@register_strategy(ThriftyDAggerConfig)
class ThriftyDAggerStrategy(GatedStrategy):
    def __init__(self, config: ThriftyDAggerConfig, round_index: int, gate=None):
        super().__init__(config, round_index, gate)
        self.novelty = OnlineQuantile(config.alpha, self.thresholds["delta"])
        self.risk = OnlineQuantile(config.alpha, self.thresholds["beta_risk"])

    def reset(self, rng):
        if self.config.refit:  # thresholds from every learner step of the round's earlier episodes
            self.thresholds["delta"], self.thresholds["beta_risk"] = self.novelty.refit(), self.risk.refit()
        super().reset(rng)
        self.stats |= {"switches_to_novelty": 0, "switches_to_risk": 0, "delta": self.thresholds["delta"],
                       "beta_risk": self.thresholds["beta_risk"]}

    def gate_decision(self, policy_action, expert_action, signals):
        novelty = signals.doubt
        action = np.asarray(self.learner_action(policy_action, signals), np.float64)
        q = predict(self.gate.nets["q"], signals.features[None], action.astype(np.float32)[None])[0]
        risk = 1.0 - float(q)
        th = self.thresholds
        if self.expert_in_control:
            agree = float(np.sum((action - expert_action) ** 2)) < th["agree_sq"]
            return self.learner(novelty) if agree and risk <= th["beta_back"] else self.expert(novelty)
        self.novelty.observe(novelty)
        self.risk.observe(risk)
        if novelty > th["delta"]:
            return self.expert(novelty, "novelty")
        if risk > th["beta_risk"]:
            return self.expert(novelty, "risk")
        return self.learner(novelty)
