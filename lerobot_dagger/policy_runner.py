"""`PolicyRunner`: a LeRobot policy checkpoint with its processors, acting on env observations one step at a time.

A policy may read a window of observations (diffusion's `n_obs_steps`: LeRobot's `observation_delta_indices`
[1 − n, ..., 0]). The runner keeps that window itself, for every caller: `act` appends each observation to the
episode's history and plans from the window, `window()` is the input at the last observation (for a gate's fresh
chunk or a doubt estimate at the current state), and `windows()` builds the same windows over a dataset's frames.
Frames before an episode's first repeat it, as LeRobot pads a training window at an episode's start and as
diffusion's own queues fill on the first step. A handover (`handover()`) drops the queued actions and keeps the
history, so a re-plan after the expert's steps reads the frames the expert left, as the training frames do.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.checkpoints import resolve_checkpoint
from lerobot_dagger.relative_actions import has_relative_steps


def window_rows(episode: np.ndarray, steps: int) -> np.ndarray:
    """(N, steps) int64: for each of N frames ordered by episode then frame (`episode`, (N,) episode indices), the
    rows of its observation window, oldest first, the episode's first row repeated before its start."""
    episode = np.asarray(episode).reshape(-1)
    n = len(episode)
    first = np.zeros(n, np.int64)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    first[starts] = starts
    first = np.maximum.accumulate(first)  # each row's episode start
    offsets = np.arange(1 - steps, 1)
    return np.maximum(np.arange(n)[:, None] + offsets[None, :], first[:, None])


class PolicyRunner:
    """A LeRobot policy checkpoint with its processors, acting on env observations one step at a time.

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
        self.n_obs_steps = _window_length(config)
        # The runner queues the chunk itself where LeRobot's select_action would not plan as trained: relative
        # chunks (anchored at their first state), and observation windows (diffusion's select_action keeps its own
        # window, which a handover's reset would empty, and then predict_action_chunk reads that, not its batch).
        self._own_queue = self.relative_chunks or self.n_obs_steps > 1
        self._queue: collections.deque = collections.deque()
        self._history: collections.deque = collections.deque(maxlen=self.n_obs_steps)

    def reset(self) -> None:
        """A new episode: drop the queued actions and the observation history."""
        self.policy.reset()
        self._queue.clear()
        self._history.clear()

    def handover(self) -> None:
        """Control changed hands mid-episode: drop the queued actions (planned for another situation), keep the
        observation history."""
        if not self._own_queue:
            self.policy.reset()
        self._queue.clear()

    def _tensors(self, frames: dict[str, np.ndarray]) -> dict:
        """Batched frames (key → (B, ...) numpy) → the policy's input tensors (images to (B, 3, H, W) in [0, 1])."""
        torch = self._torch
        batch = {}
        for key in self.input_keys:
            value = frames[key]
            tensor = torch.from_numpy(np.ascontiguousarray(value))
            if value.dtype == np.uint8:  # (B, [T,] H, W, 3) uint8 → (B, [T,] 3, H, W) in [0, 1], as LeRobot's env path
                tensor = tensor.movedim(-1, -3).float() / 255.0
            batch[key] = tensor
        return batch

    def frames(self, obs: dict) -> dict[str, np.ndarray]:
        """One env observation as a batch of one frame (the policy's input keys → (1, ...) arrays)."""
        frame = schema.observation_to_frame(obs, {k: {} for k in self.input_keys})
        return {k: v[None] for k, v in frame.items()}

    def window(self) -> dict[str, np.ndarray]:
        """The policy's input at the last observation `act` was given: (1, n_obs_steps, ...) arrays for a policy
        with an observation window, (1, ...) for one without."""
        if not self._history:
            raise RuntimeError("PolicyRunner.window() before any act() of the episode; expected act(obs) first")
        if self.n_obs_steps == 1:
            return {k: v[None] for k, v in self._history[-1].items()}
        return {k: np.stack([h[k] for h in self._history])[None] for k in self._history[-1]}

    def windows(self, inputs: dict[str, np.ndarray], episode: np.ndarray) -> dict[str, np.ndarray]:
        """Dataset frames (key → (N, ...) arrays ordered by episode then frame; `episode` (N,) their episode
        indices) → the policy's inputs there: (N, n_obs_steps, ...) windows (`window_rows`), or `inputs` as they
        are for a policy without a window."""
        episode = np.asarray(episode).reshape(-1)
        n = {len(v) for v in inputs.values()}
        if n != {len(episode)}:
            raise ValueError(f"windows(): {len(episode)} episode indices for inputs of {sorted(n)} rows; expected "
                             f"one episode index per row")
        if self.n_obs_steps == 1:
            return inputs
        rows = window_rows(episode, self.n_obs_steps)
        return {k: v[rows] for k, v in inputs.items()}

    def observe(self, obs: dict) -> None:
        """Append one env observation to the episode's history (what `window()` then reads) without acting."""
        frame = {k: v[0] for k, v in self.frames(obs).items()}
        while len(self._history) < self.n_obs_steps - 1:  # an episode's first frame fills its window
            self._history.append(frame)
        self._history.append(frame)

    def act(self, obs: dict) -> np.ndarray:
        """(14,) float32 action for one env observation (gym-aloha keys), the next of the episode."""
        self.observe(obs)
        if not self._own_queue:
            with self._torch.inference_mode():
                action = self.postprocessor(self.policy.select_action(self.preprocessor(self._tensors(self.window()))))
            return action.squeeze(0).cpu().numpy().astype(np.float32)
        if not self._queue:  # as select_action, but the chunk is postprocessed whole, at its first state
            self._queue.extend(self.chunks(self.window(), steps=self.policy.config.n_action_steps)[0]
                               .astype(np.float32))
        return self._queue.popleft()

    def chunks(self, frames: dict[str, np.ndarray], *, stochastic: bool = False,
               steps: int | None = None) -> np.ndarray:
        """(B, S, 14) float64: the first S (`steps`, default the whole chunk) actions of a fresh chunk at each of a
        batch of frames (key → (B, ...) arrays, or (B, n_obs_steps, ...) windows for a policy with an observation
        window: `window`, `windows`), in action units (the queue and the history untouched).

        `stochastic`: one stochastic pass per row (`lerobot_compat.sampling.stochastic_chunk`: ACT's dropout
        active, diffusion's sampling) instead of the deterministic prediction.
        """
        from lerobot_dagger.lerobot_compat.sampling import stochastic_chunk

        self._check_window(frames)
        torch = self._torch
        with torch.inference_mode():
            batch = self.preprocessor(self._tensors(frames))
            chunk = stochastic_chunk(self.policy, batch) if stochastic else self.policy.predict_action_chunk(batch)
            chunk = self.postprocessor(chunk[:, :steps])
        return chunk.cpu().numpy().astype(np.float64)

    def first_actions(self, frames: dict[str, np.ndarray], *, stochastic: bool = False) -> np.ndarray:
        """(B, 14) float64: the first action of a fresh chunk at each of a batch of frames (`chunks`, one step)."""
        return self.chunks(frames, stochastic=stochastic, steps=1)[:, 0]

    def _check_window(self, frames: dict[str, np.ndarray]) -> None:
        if self.n_obs_steps == 1:
            return
        for key in self.input_keys:
            shape = frames[key].shape
            if len(shape) < 3 or shape[1] != self.n_obs_steps:
                raise ValueError(f"{key} has shape {shape}; this policy reads windows of {self.n_obs_steps} "
                                 f"observations, expected (B, {self.n_obs_steps}, ...) (PolicyRunner.windows)")

    @property
    def action_std(self) -> np.ndarray:
        """(14,) float64: the action std the policy was normalized with, plus LeRobot's 1e-8 (the units of its loss)."""
        stats = next(s.stats["action"] for s in self.postprocessor.steps
                     if getattr(s, "stats", None) and "action" in s.stats)
        return 1e-8 + np.asarray(stats["std"], dtype=np.float64).reshape(-1)


def _window_length(config) -> int:
    """Observations a policy reads per step (LeRobot's `observation_delta_indices`: None, or [1 − n, ..., 0])."""
    indices = config.observation_delta_indices
    if not indices:
        return 1
    if list(indices) != list(range(1 - len(indices), 1)):
        raise ValueError(f"{config.type}: observation_delta_indices={list(indices)} is not supported; expected a "
                         f"window of consecutive frames ending at the current one, [1 - n, ..., 0]")
    return len(indices)
