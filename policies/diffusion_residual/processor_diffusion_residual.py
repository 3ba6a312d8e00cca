"""Processors of the `diffusion_residual` policy (the factory LeRobot looks up by the type's name)."""

from __future__ import annotations

from lerobot_dagger.policies.residual.processor_residual import make_residual_pre_post_processors


def make_diffusion_residual_pre_post_processors(config, dataset_stats=None):
    """Batching and device placement only; the base's own processors normalize (`processor_residual`)."""
    return make_residual_pre_post_processors(config, dataset_stats)
