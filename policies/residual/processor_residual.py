"""Processors of a residual policy: batching and device placement only.

The residual normalizes nothing itself: its base's own saved processors (inside the policy) normalize what the
base and the head see, so the base keeps exactly the statistics it was trained with. The training batch keeps the
per-frame `intervention` flag, which LeRobot's stock `batch_to_transition` drops, because the targets depend on it.
"""

from __future__ import annotations

from typing import Any

from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    TransitionKey,
)
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from lerobot_dagger.schema import INTERVENTION


def batch_to_transition_with_intervention(batch: dict[str, Any]):
    """LeRobot's `batch_to_transition`, with `intervention` kept in the complementary data (→ back in the batch)."""
    transition = batch_to_transition(batch)
    if INTERVENTION in batch:
        extra = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        transition[TransitionKey.COMPLEMENTARY_DATA] = {**extra, INTERVENTION: batch[INTERVENTION]}
    return transition


def make_residual_pre_post_processors(config, dataset_stats=None):
    """(preprocessor, postprocessor) of a residual policy; `dataset_stats` is unused (see the module docstring)."""
    del dataset_stats
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
               DeviceProcessorStep(device=config.device)],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME,
        to_transition=batch_to_transition_with_intervention,
        to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline(
        steps=[DeviceProcessorStep(device="cpu")],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
