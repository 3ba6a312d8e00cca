"""Evaluate a policy: success rate with a Wilson 95% interval over episodes on held-out seeds.

Evaluation episode i of seed `s` resets with `EVAL_SEED_OFFSET + s·100000 + i`, disjoint from every collection
seed (`collection.collection_seed`), so the same seed gives the same held-out scenes to every strategy and round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tqdm import tqdm

from lerobot_dagger.checkpoints import check_policy_features
from lerobot_dagger.config import EvalSettings, SceneSettings
from lerobot_dagger.rollout import RolloutSpec, iter_episodes

EVAL_SEED_OFFSET = 10**9


def eval_seeds(base: int, n: int) -> list[int]:
    """The `n` held-out reset seeds of evaluation seed `base`."""
    return [EVAL_SEED_OFFSET + base * 100_000 + i for i in range(n)]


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
    # At 0 and n successes the bound is exactly 0 / 1 (the float arithmetic leaves a rounding residue).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


@dataclass(frozen=True)
class EvalResult:
    """Successes of one evaluation; `as_dict()` gives the metrics fields (`success_rate`, `success_ci_low`, ...)."""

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


def evaluate(checkpoint: str, scene: SceneSettings, settings: EvalSettings, *, seed: int,
             progress: bool = True) -> EvalResult:
    """Roll out the policy alone (no expert) on `settings.episodes` held-out seeds of `seed` (`eval_seeds`);
    success = the task's final reward stage reached within `scene.episode_length` steps."""
    settings.validate()
    scene.validate()
    check_policy_features(checkpoint, scene.features(), where=f"task={scene.task}, obs_type={scene.obs_type}")
    seeds = eval_seeds(seed, settings.episodes)
    spec = RolloutSpec(scene=scene.copy(), strategy=None, checkpoint=str(checkpoint), device=settings.device)
    episodes = iter_episodes(spec, seeds, settings.num_envs)
    results = list(tqdm(episodes, total=len(seeds), desc="eval", unit="ep", disable=not progress))
    k = sum(r.success for r in results)
    low, high = wilson_interval(k, len(results))
    stage = sum(r.max_reward_stage for r in results) / max(len(results), 1)
    return EvalResult(k, len(results), k / max(len(results), 1), low, high, stage, tuple(int(s) for s in seeds))
