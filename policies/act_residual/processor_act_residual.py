"""Processors of the `act_residual` policy (LeRobot's factory looks up `make_act_residual_pre_post_processors` here)."""

from __future__ import annotations

from lerobot_dagger.policies.residual.processor_residual import make_residual_pre_post_processors


def make_act_residual_pre_post_processors(config, dataset_stats=None):
    """Batching and device placement only; the base's own processors normalize (`processor_residual`)."""
    return make_residual_pre_post_processors(config, dataset_stats)
