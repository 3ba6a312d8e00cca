"""Doubt: how much a learner's candidates disagree about the first action at a state (ThriftyDAgger's novelty).

doubt(s) = mean over the action's dims of the per-dim variance of the first predicted action across
candidates, in the env's action units (rad for joints, normalized opening for grippers). The candidates are either

* `mc_dropout`: `passes` stochastic forward passes of the round's policy (ACT's dropout active; diffusion's own
  sampling), one batched forward per state, or
* `ensemble`: the round's policy (member 0, trained on all episodes, the one that acts and is evaluated) and
  `members − 1` more policies trained by LeRobot's trainer on bootstrap resamples of the episodes, each with its
  own seed (`gate_training.train_members`).

Stochastic passes draw from torch's global generator; `reset(seed)` reseeds it per episode so an episode's doubts
depend only on its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_dagger.errors import ConfigError

ESTIMATORS = ("mc_dropout", "ensemble")


@dataclass
class DoubtSettings:
    """The doubt estimator (`--strategy.doubt.*`)."""

    # "mc_dropout" | "ensemble"
    estimator: str = "mc_dropout"
    # mc_dropout: stochastic passes per state (M).
    passes: int = 8
    # ensemble: policies in the ensemble (K, member 0 included).
    members: int = 5

    def validate(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"doubt.estimator={self.estimator!r} is invalid; expected one of {list(ESTIMATORS)}")
        if not isinstance(self.passes, int) or self.passes < 2:
            raise ConfigError(f"doubt.passes={self.passes!r} is invalid; expected an integer >= 2 (M)")
        if not isinstance(self.members, int) or self.members < 2:
            raise ConfigError(f"doubt.members={self.members!r} is invalid; expected an integer >= 2 (K)")


def action_variance(candidates: np.ndarray) -> np.ndarray:
    """Doubt of candidate actions (P, B, A) → (B,): per-dim variance over the P candidates, averaged over A."""
    c = np.asarray(candidates, dtype=np.float64)
    return c.var(axis=0).mean(axis=-1)


class DoubtEstimator:
    """Doubt of a round's learner on batches of observation frames.

    Args:
        settings: the estimator.
        policy: the round's `PolicyRunner` (member 0).
        members: for `ensemble`, the other K − 1 `PolicyRunner`s.
    """

    def __init__(self, settings: DoubtSettings, policy, members=()):
        settings.validate()
        if settings.estimator == "ensemble" and len(members) != settings.members - 1:
            raise ConfigError(f"doubt.members={settings.members} needs {settings.members - 1} more policies, got "
                              f"{len(members)}")
        self.settings = settings
        self.policy = policy
        self.members = list(members)

    def reset(self, seed: int) -> None:
        import torch

        torch.manual_seed(int(seed))

    def doubt(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        """(B,) doubts for a batch of frames (observation keys → (B, ...) arrays)."""
        if self.settings.estimator == "mc_dropout":
            m = self.settings.passes
            tiled = {k: np.repeat(v[None], m, axis=0).reshape(-1, *v.shape[1:]) for k, v in frames.items()}
            first = self.policy.first_actions(tiled, stochastic=True)
            return action_variance(first.reshape(m, -1, first.shape[-1]))
        candidates = [r.first_actions(frames) for r in [self.policy, *self.members]]
        return action_variance(np.stack(candidates))
