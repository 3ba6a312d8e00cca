"""`PolicyRunner`: a LeRobot policy checkpoint with its processors, acting on single env observations."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.checkpoints import resolve_checkpoint
from lerobot_dagger.relative_actions import has_relative_steps


class PolicyRunner:
    """A LeRobot policy checkpoint with its processors, acting on single env observations.

    Args:
        checkpoint: a `pretrained_model/` folder written by LeRobot's trainer, or a checkpoint step / training run
            folder holding one (`checkpoints.resolve_checkpoint`).
        device: torch device for inference.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        import torch
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        import lerobot_dagger.policies  # noqa: F401  (checkpoints of the plugin's own policy types load too)
        from lerobot_dagger.lerobot_compat.policy_config import load_policy_config

        path = resolve_checkpoint(checkpoint)
        self.path = path
        self._torch = torch
        config = load_policy_config(path)
        config.device = device
        config.pretrained_path = path
        self.policy = get_policy_class(config.type).from_pretrained(path, config=config)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
        )
        self.input_keys = tuple(config.input_features)
        self.device = device
        # A checkpoint trained on relative action chunks (lerobot_dagger.relative_actions) must anchor every chunk
        # at the state it was predicted from; the per-step select_action path would re-anchor queued actions.
        self.relative_chunks = has_relative_steps(self.preprocessor, self.postprocessor)
        self._queue: collections.deque = collections.deque()

    def reset(self) -> None:
        """Drop queued actions (new episode or handover)."""
        self.policy.reset()
        self._queue.clear()

    def _tensors(self, frames: dict[str, np.ndarray]) -> dict:
        """Batched frames (key → (B, ...) numpy) → the policy's input tensors (images to (B, 3, H, W) in [0, 1])."""
        torch = self._torch
        batch = {}
        for key in self.input_keys:
            value = frames[key]
            tensor = torch.from_numpy(np.ascontiguousarray(value))
            if value.dtype == np.uint8:  # (B, H, W, 3) uint8 → (B, 3, H, W) float in [0, 1], as LeRobot's env path
                tensor = tensor.permute(0, 3, 1, 2).float() / 255.0
            batch[key] = tensor
        return batch

    def frames(self, obs: dict) -> dict[str, np.ndarray]:
        """One env observation as a batch of one frame (the policy's input keys → (1, ...) arrays)."""
        frame = schema.observation_to_frame(obs, {k: {} for k in self.input_keys})
        return {k: v[None] for k, v in frame.items()}

    def act(self, obs: dict) -> np.ndarray:
        """(14,) float32 action for one env observation (gym-aloha keys)."""
        torch = self._torch
        batch = self._tensors(self.frames(obs))
        with torch.inference_mode():
            if not self.relative_chunks:
                action = self.postprocessor(self.policy.select_action(self.preprocessor(batch)))
                return action.squeeze(0).cpu().numpy().astype(np.float32)
            if not self._queue:  # as ACT's select_action, but the chunk is postprocessed whole, at its first state
                chunk = self.policy.predict_action_chunk(self.preprocessor(batch))[
                    :, : self.policy.config.n_action_steps
                ]
                self._queue.extend(self.postprocessor(chunk).squeeze(0).cpu().numpy().astype(np.float32))
            return self._queue.popleft()

    def chunks(self, frames: dict[str, np.ndarray], *, stochastic: bool = False,
               steps: int | None = None) -> np.ndarray:
        """(B, S, 14) float64: the first S (`steps`, default the whole chunk) actions of a fresh chunk at each of a
        batch of frames, in action units (the queue untouched).

        `stochastic`: one stochastic pass per row (`lerobot_compat.sampling.stochastic_chunk`: ACT's dropout
        active, diffusion's sampling) instead of the deterministic prediction.
        """
        from lerobot_dagger.lerobot_compat.sampling import stochastic_chunk

        torch = self._torch
        with torch.inference_mode():
            batch = self.preprocessor(self._tensors(frames))
            chunk = stochastic_chunk(self.policy, batch) if stochastic else self.policy.predict_action_chunk(batch)
            chunk = self.postprocessor(chunk[:, :steps])
        return chunk.cpu().numpy().astype(np.float64)

    def first_actions(self, frames: dict[str, np.ndarray], *, stochastic: bool = False) -> np.ndarray:
        """(B, 14) float64: the first action of a fresh chunk at each of a batch of frames (`chunks`, one step)."""
        return self.chunks(frames, stochastic=stochastic, steps=1)[:, 0]

    @property
    def action_std(self) -> np.ndarray:
        """(14,) float64: the action std the policy was normalized with, plus LeRobot's 1e-8 (the units of its loss)."""
        stats = next(s.stats["action"] for s in self.postprocessor.steps
                     if getattr(s, "stats", None) and "action" in s.stats)
        return 1e-8 + np.asarray(stats["std"], dtype=np.float64).reshape(-1)
