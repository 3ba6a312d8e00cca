"""Relative action chunks: train a chunked policy on `action[t+k] - state[t]`, execute `state[t] + chunk[k]`.

Why: the experts label every state with a short step from the *current* pose, while absolute joint targets
spread over tenths of a radian across demonstrations; in absolute targets a small fitting error is as large as
that step, and a target inside a joint's friction dead band (frictionloss / kp, 0.04-0.075 rad at shoulder and
elbow here) leaves the arm resting short of its goal. Chunks relative to the state they start from are tighter
(per-joint std 1.6-4x smaller on the transfer cube's picking arm, chunk 20), so the same normalized error is that
much smaller in radians, and along a chunk the targets still move away from a resting arm as the expert's did.
Measured (README): it makes grasps reliable but not the whole task; off by default.

Convention (openpi's and LeRobot's `RelativeActionsProcessorStep`): every action of a chunk predicted at step t
is relative to `observation.state[t]` on the non-gripper dimensions (gripper commands are open/close levels and
stay absolute, LeRobot's default exclusion). So:
  * training: LeRobot's own `RelativeActionsProcessorStep(enabled=True)` at the head of the preprocessor subtracts
    the frame's state from its (B, T, D) action chunk, and the normalizer uses the stats of relative chunks
    (`relative_action_stats`, LeRobot's `compute_relative_action_stats`); `AbsoluteActionsProcessorStep` after
    the unnormalizer adds the cached state back. `add_relative_steps` inserts the pair; the checkpoint saves it.
  * inference must anchor a whole chunk at the state of the step that predicted it. LeRobot 0.6.1's per-step
    loop (pre -> `select_action` -> post) would re-anchor queued actions to later states (LeRobot's own rollout
    refuses relative policies for that reason), so `lerobot_dagger.policy_runner.PolicyRunner` runs such a checkpoint
    by chunks: `predict_action_chunk`, the first `n_action_steps` postprocessed together, then served in order.
The dataset always holds absolute actions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_dagger.errors import DatasetMismatchError

__all__ = [
    "EXCLUDE_JOINTS",
    "add_relative_steps",
    "checkpoint_uses_relative_actions",
    "has_relative_steps",
    "relative_action_stats",
    "relative_mask",
]

#: Action names containing one of these stay absolute.
EXCLUDE_JOINTS = ("gripper",)
_ACTION = "action"
_STATE = "observation.state"


def _relative_step(action_names: Sequence[str]):
    from lerobot.processor import RelativeActionsProcessorStep

    return RelativeActionsProcessorStep(
        enabled=True, exclude_joints=list(EXCLUDE_JOINTS), action_names=list(action_names)
    )


def relative_mask(action_names: Sequence[str]) -> np.ndarray:
    """(D,) bool: True for the dimensions that are relative (the ones LeRobot's steps convert).

    Computed by LeRobot's own step, so it is the rule the checkpoint's processors apply.
    """
    return np.asarray(_relative_step(action_names)._build_mask(len(action_names)), dtype=bool)


def relative_action_stats(hf_dataset, features: dict, chunk_size: int) -> dict[str, np.ndarray]:
    """Normalization stats of relative chunks over every full chunk inside an episode (LeRobot's function).

    Args:
        hf_dataset: the frames to train on (`action`, `observation.state`, `episode_index` columns).
        features: the dataset's features (`action` names decide the mask).
        chunk_size: the policy's action horizon (ACT `chunk_size`).
    """
    from lerobot.datasets.compute_stats import compute_relative_action_stats

    names = (features[_ACTION].get("names"), features[_STATE].get("names"))
    if names[0] != names[1]:
        raise DatasetMismatchError(
            f"relative actions need {_ACTION!r} and {_STATE!r} with the same names in the same order; got {names[0]} "
            f"and {names[1]}"
        )
    return compute_relative_action_stats(hf_dataset, features, chunk_size, exclude_joints=list(EXCLUDE_JOINTS))


def has_relative_steps(preprocessor, postprocessor) -> bool:
    """True when the pipelines hold the relative/absolute pair (as `add_relative_steps` inserts it)."""
    from lerobot.processor import AbsoluteActionsProcessorStep, RelativeActionsProcessorStep

    rel = any(isinstance(s, RelativeActionsProcessorStep) and s.enabled for s in preprocessor.steps)
    absolute = any(isinstance(s, AbsoluteActionsProcessorStep) and s.enabled for s in postprocessor.steps)
    return rel and absolute


def add_relative_steps(preprocessor, postprocessor, action_names: Sequence[str]) -> None:
    """Insert the relative step before the normalizer and the absolute step after the unnormalizer.

    In place; a no-op when both are already there (a warm start from a relative checkpoint loads them).
    """
    from lerobot.processor import AbsoluteActionsProcessorStep, NormalizerProcessorStep, UnnormalizerProcessorStep

    if has_relative_steps(preprocessor, postprocessor):
        return
    rel = _relative_step(action_names)
    pre = preprocessor.steps
    at = next((i for i, s in enumerate(pre) if isinstance(s, NormalizerProcessorStep)), len(pre))
    pre.insert(at, rel)  # before the normalizer: actions and the cached state are converted in radians
    post = postprocessor.steps
    at = next((i + 1 for i, s in enumerate(post) if isinstance(s, UnnormalizerProcessorStep)), 0)
    post.insert(at, AbsoluteActionsProcessorStep(enabled=True, relative_step=rel))


def checkpoint_uses_relative_actions(checkpoint: str | Path) -> bool:
    """Whether a saved `pretrained_model/` folder's processors hold the pair (`has_relative_steps` on them)."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

    pipelines = [
        PolicyProcessorPipeline.from_pretrained(str(checkpoint), config_filename=f"{name}.json")
        for name in (POLICY_PREPROCESSOR_DEFAULT_NAME, POLICY_POSTPROCESSOR_DEFAULT_NAME)
    ]
    return has_relative_steps(*pipelines)
