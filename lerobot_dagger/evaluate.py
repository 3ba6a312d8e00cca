"""Evaluate a policy: success rate with a Wilson 95% interval over episodes on held-out seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from tqdm import tqdm

from lerobot_dagger.collect import RolloutSpec, SceneConfig, iter_episodes


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (default 95%); (0, 1) when n == 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class EvalResult:
    successes: int
    n_episodes: int
    success_rate: float
    ci_low: float
    ci_high: float
    mean_max_reward_stage: float
    seeds: tuple[int, ...]

    def as_dict(self) -> dict:
        return {
            "success_rate": self.success_rate, "success_ci_low": self.ci_low, "success_ci_high": self.ci_high,
            "n_eval_episodes": self.n_episodes, "eval_successes": self.successes,
            "mean_max_reward_stage": self.mean_max_reward_stage,
        }


def evaluate(checkpoint: str, scene: SceneConfig, seeds: Sequence[int], *, num_envs: int = 1, device: str = "cpu",
             progress: bool = True) -> EvalResult:
    """Roll out the policy alone (no expert) from each seed; success = the task's final reward stage reached."""
    spec = RolloutSpec(scene=scene, strategy=None, checkpoint=str(checkpoint), device=device)
    results = list(tqdm(iter_episodes(spec, seeds, num_envs), total=len(seeds), desc="eval", unit="ep", disable=not progress))
    k = sum(r.success for r in results)
    low, high = wilson_interval(k, len(results))
    stage = sum(r.max_reward_stage for r in results) / max(len(results), 1)
    return EvalResult(k, len(results), k / max(len(results), 1), low, high, stage, tuple(int(s) for s in seeds))
