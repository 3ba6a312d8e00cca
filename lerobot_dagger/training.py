"""Retrain a policy on DAgger data through LeRobot's own trainer, with intervention-aware frame selection.

This module is the only bridge between lerobot-dagger datasets and `lerobot.scripts.lerobot_train.train`. The
policies stay stock `act` / `diffusion` (checkpoints load with plain LeRobot); what changes is *which* frames the
trainer sees and *which* chunk targets count in the loss:

* `TrainingView` wraps the (round-filtered) `LeRobotDataset` the trainer builds. It serves every non-camera
  feature, the delta-timestamp windows (`action` chunk, `observation.*` history) and their `<key>_is_pad` masks
  from in-memory tensors (LeRobot's per-sample HF-datasets path is ~40% of a CPU step for state-only data);
  camera features, if any, still come from the base dataset. In the "labels" / "weighted" modes it also marks
  as padding every `action` target outside the contiguous expert-labelled run that contains the sampled frame,
  so ACT's masked L1 (and Diffusion's, with `do_mask_loss_for_padding=True`) ignores them. Masked targets hold
  the nearest label of the run (like LeRobot's episode-end padding), never an autonomous action.
* `WeightedFrameSampler` replaces `EpisodeAwareSampler`: per-frame weights (0 for frames without a label in the
  "labels" / "weighted" modes, ×`onset_weight` within `onset_window` steps after each correction onset, a
  recency factor per round), deterministic from `(seed, epoch)`, with the same `__iter__` / `__len__` /
  `set_epoch` / `state_dict` / `load_state_dict` interface the trainer uses (resume included).

Why this injection point: ACT's `forward` has no per-sample reduction (so LeRobot's `sample_weighting` cannot be
used), the preprocessor's `batch_to_transition` drops custom columns such as `intervention` before
`policy.forward`, and the sampler is hard-coded in `train()`. The only seams that need no fork of the trainer and
no custom policy are the two names `train()` looks up in its own module namespace: `make_train_eval_datasets` and
`EpisodeAwareSampler`. `_trainer_hooks` swaps them (plus `update_policy`, wrapped only to record the loss) for
the duration of one `train()` call and always restores them. This is pinned to lerobot 0.6.1, whose
`scripts/lerobot_train.py` imports these names at module level; a different version only warns, a missing name
raises.

Entry points: `train_policy(...)` (Python) and `lerobot-dagger train ...` (`main`, a draccus CLI through
`lerobot.configs.parser.wrap()`, so `--policy.type=act --policy.dim_model=128` work as in `lerobot-train`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import importlib
import json
import logging
import math
import sys
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.schedulers import LRSchedulerConfig

from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError, DatasetMismatchError, DatasetNotFoundError
from lerobot_dagger.relative_actions import checkpoint_uses_relative_actions
from lerobot_dagger.schema import DAGGER_ROUND, EXPERT_LABELED, INTERVENTION

logger = logging.getLogger(__name__)

__all__ = [
    "MODES",
    "TrainCLIConfig",
    "TrainResult",
    "TrainingView",
    "TrainingViewConfig",
    "WeightedFrameSampler",
    "episodes_for_rounds",
    "frame_weights",
    "main",
    "make_train_config",
    "train_policy",
]

#: The lerobot version whose `scripts/lerobot_train.py` the injection was written against.
PINNED_LEROBOT_VERSION = "0.6.1"
#: Training modes of `TrainingViewConfig.mode`.
MODES = ("all", "labels", "weighted")
_ACTION = "action"


# --------------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------------
@dataclass
class TrainingViewConfig:
    """Which frames the trainer samples and which chunk targets count in the loss.

    Modes:
        "all": every frame, uniformly (stock LeRobot behaviour; `action` as recorded, padding only past the
            episode end).
        "labels": only frames whose `action` is an expert label (`expert_labeled`), uniformly; in each sampled
            chunk, targets outside the contiguous labelled run containing the frame are padding
            (`action_is_pad=True`), e.g. a 7-frame correction trained with chunk 20 contributes 7, 6, ... valid
            targets, never the autonomous actions that followed it.
        "weighted": the frames and masks of "labels", sampled with replacement with weight
            `onset_weight` for the `onset_window` frames starting at each correction onset (a False→True edge
            of `intervention` inside an episode, as CR-DAgger oversamples correction starts; frame 0 of an
            episode is never an onset: nothing was being corrected), and, if `recency_decay` is set, a factor
            `recency_decay ** (newest_round - round)` per episode (newest round in the training set = 1).

    Attributes:
        mode: one of `MODES`.
        onset_weight: sampling weight multiplier in the onset window ("weighted"), > 0.
        onset_window: number of frames from the onset (inclusive) that get `onset_weight` ("weighted"), >= 1.
        recency_decay: per-round decay in (0, 1] ("weighted" only); None = no recency weighting.
    """

    mode: str = "all"
    onset_weight: float = 4.0
    onset_window: int = 10
    recency_decay: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"TrainingViewConfig.mode={self.mode!r} is invalid; expected one of {list(MODES)}")
        if not (isinstance(self.onset_weight, (int, float)) and math.isfinite(self.onset_weight) and self.onset_weight > 0):
            raise ConfigError(f"TrainingViewConfig.onset_weight={self.onset_weight!r} is invalid; expected a finite number > 0")
        if isinstance(self.onset_window, bool) or not isinstance(self.onset_window, int) or self.onset_window < 1:
            raise ConfigError(f"TrainingViewConfig.onset_window={self.onset_window!r} is invalid; expected an integer >= 1")
        if self.recency_decay is not None:
            if not (isinstance(self.recency_decay, (int, float)) and 0 < self.recency_decay <= 1):
                raise ConfigError(
                    f"TrainingViewConfig.recency_decay={self.recency_decay!r} is invalid; expected None or a number in (0, 1]"
                )
            if self.mode != "weighted":
                raise ConfigError(
                    f"TrainingViewConfig.recency_decay={self.recency_decay!r} needs mode='weighted' (mode={self.mode!r})"
                )

    @property
    def masks_unlabeled(self) -> bool:
        """True when targets outside the labelled run are padding (modes "labels" and "weighted")."""
        return self.mode != "all"


@dataclass(frozen=True)
class TrainResult:
    """What a `train_policy` call produced.

    Attributes:
        checkpoint_dir: the final checkpoint's `pretrained_model` folder (load it with
            `ACTPolicy.from_pretrained(checkpoint_dir)` / `DiffusionPolicy.from_pretrained(...)`); its parent is
            `<output_dir>/checkpoints/<step>` (also reachable as `checkpoints/last`).
        steps: optimizer steps run in this call.
        seconds: wall-clock seconds of the `lerobot_train.train` call (dataset loading and saving included).
        final_loss: mean training loss (the policy's own loss, normalized units) over the last
            min(10, steps) steps.
        losses: the training loss of every step of this call, in order.
        num_frames: frames in the training set (selected rounds), before mode/weight selection.
        num_sampled_frames: frames with a positive sampling weight.
    """

    checkpoint_dir: Path
    steps: int
    seconds: float
    final_loss: float
    losses: tuple[float, ...] = ()
    num_frames: int = 0
    num_sampled_frames: int = 0


# --------------------------------------------------------------------------------------------------------------
# Per-frame label structure and sampling weights
# --------------------------------------------------------------------------------------------------------------
def _runs(flags: np.ndarray, ep_start: np.ndarray, ep_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) of the contiguous True run, within its episode, containing each frame.

    Args:
        flags: (N,) bool per frame (rows contiguous per episode).
        ep_start, ep_end: (N,) int64 row bounds [start, end) of each frame's episode.

    Returns:
        (run_start, run_end), both (N,) int64; for a False frame i, run_start = run_end = i (empty run).
    """
    n = len(flags)
    idx = np.arange(n, dtype=np.int64)
    # A run breaks where the flag changes or an episode starts.
    boundary = np.ones(n, dtype=bool)
    boundary[1:] = (flags[1:] != flags[:-1]) | (ep_start[1:] != ep_start[:-1])
    run_id = np.cumsum(boundary) - 1
    starts = idx[boundary]
    ends = np.append(starts[1:], n)
    run_start, run_end = starts[run_id], ends[run_id]
    run_start = np.where(flags, run_start, idx)
    run_end = np.where(flags, run_end, idx)
    return run_start, run_end


def _onsets(intervention: np.ndarray, ep_start: np.ndarray) -> np.ndarray:
    """(N,) bool: True at each correction onset, a False→True edge of `intervention` inside an episode."""
    onset = np.zeros(len(intervention), dtype=bool)
    onset[1:] = intervention[1:] & ~intervention[:-1] & (ep_start[1:] == ep_start[:-1])
    return onset


def frame_weights(
    config: TrainingViewConfig,
    *,
    expert_labeled: np.ndarray | None,
    intervention: np.ndarray | None,
    dagger_round: np.ndarray | None,
    ep_start: np.ndarray,
    ep_end: np.ndarray,
    drop_n_first_frames: int = 0,
    drop_n_last_frames: int = 0,
) -> np.ndarray:
    """Per-frame sampling weights (pure function of the per-frame columns).

    Args:
        config: the mode and its parameters.
        expert_labeled, intervention, dagger_round: (N,) per-frame columns (bool, bool, int); only those the mode
            needs may be None.
        ep_start, ep_end: (N,) int64 row bounds [start, end) of each frame's episode.
        drop_n_first_frames, drop_n_last_frames: frames never sampled at the start / end of each episode (as
            LeRobot's `EpisodeAwareSampler`; Diffusion asks for `drop_n_last_frames=7`).

    Returns:
        (N,) float64 weights >= 0 (unnormalized): "all" 1; "labels" 1 on labelled frames else 0; "weighted"
        the "labels" weights × `onset_weight` in the onset windows × recency factor.
    """
    n = len(ep_start)
    w = np.ones(n, dtype=np.float64)
    if config.mode in ("labels", "weighted"):
        if expert_labeled is None:
            raise DatasetMismatchError(f"mode={config.mode!r} needs the per-frame column {EXPERT_LABELED!r}")
        w *= expert_labeled.astype(bool)
    if config.mode == "weighted":
        if intervention is None:
            raise DatasetMismatchError(f"mode='weighted' needs the per-frame column {INTERVENTION!r}")
        onset = np.flatnonzero(_onsets(intervention.astype(bool), ep_start))
        in_window = np.zeros(n, dtype=bool)
        for k in range(config.onset_window):  # overlapping windows count once (max, not product)
            pos = onset + k
            pos = pos[pos < ep_end[onset]]
            in_window[pos] = True
        w[in_window] *= config.onset_weight
        if config.recency_decay is not None:
            if dagger_round is None:
                raise DatasetMismatchError(f"recency_decay needs the per-frame column {DAGGER_ROUND!r}")
            age = dagger_round.max() - dagger_round
            w *= float(config.recency_decay) ** age.astype(np.float64)
    idx = np.arange(n)
    w[(idx < ep_start + drop_n_first_frames) | (idx >= ep_end - drop_n_last_frames)] = 0.0
    return w


class WeightedFrameSampler(torch.utils.data.Sampler[int]):
    """Frame sampler with per-frame weights, a drop-in for LeRobot's `EpisodeAwareSampler` in `train()`.

    Yields row positions of the dataset it serves (here `TrainingView` indices). One epoch is `len(self)` =
    number of frames with a positive weight. If all positive weights are equal, an epoch is a permutation of
    those frames (like the stock sampler, no repeats); otherwise it is `len(self)` draws with replacement
    proportional to the weights. The order is a pure function of `(seed, epoch)` (never the global RNG), and
    `state_dict()` / `load_state_dict()` give LeRobot's sample-exact resume (`{"epoch", "start_index"}`).
    Like the stock sampler, each `__iter__` call advances the epoch.
    """

    def __init__(self, weights: np.ndarray | Sequence[float], *, seed: int = 0):
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ConfigError("WeightedFrameSampler weights must be a 1-D array of finite values >= 0")
        support = np.flatnonzero(w > 0)
        if len(support) == 0:
            raise ConfigError(
                "No frame has a positive sampling weight (e.g. mode='labels' on rounds without expert labels)"
            )
        self.weights = w
        self.seed = int(seed)
        self._support = torch.from_numpy(support)
        positive = w[support]
        self._uniform = bool(np.all(positive == positive[0]))
        self._probs = torch.from_numpy(positive / positive.sum())
        self._epoch = 0
        self._start_index = 0

    def __len__(self) -> int:
        return len(self._support)

    def set_epoch(self, epoch: int) -> None:
        self._epoch = int(epoch)

    def state_dict(self) -> dict:
        return {"epoch": self._epoch, "start_index": self._start_index}

    def load_state_dict(self, state: dict) -> None:
        self._epoch = int(state["epoch"])
        self._start_index = int(state["start_index"])

    def epoch_order(self, epoch: int) -> torch.Tensor:
        """(len(self),) int64 row positions of `epoch`, deterministic from (seed, epoch)."""
        # Same derivation as EpisodeAwareSampler: a per-epoch generator, independent of the global RNG.
        epoch_seed = int(np.random.SeedSequence([self.seed, epoch]).generate_state(1, dtype=np.uint64)[0])
        gen = torch.Generator().manual_seed(epoch_seed)
        if self._uniform:
            picks = torch.randperm(len(self._support), generator=gen)
        else:
            picks = torch.multinomial(self._probs, len(self._support), replacement=True, generator=gen)
        return self._support[picks]

    def __iter__(self) -> Iterator[int]:
        epoch, start = self._epoch, self._start_index
        self._epoch += 1  # eagerly, as EpisodeAwareSampler (the trainer drives epochs through __iter__)
        self._start_index = 0
        return iter(self.epoch_order(epoch)[start:].tolist())


# --------------------------------------------------------------------------------------------------------------
# The dataset view
# --------------------------------------------------------------------------------------------------------------
class TrainingView(torch.utils.data.Dataset):
    """A `LeRobotDataset` as the trainer sees it: same items, in-memory low-dim path, label-aware action masks.

    `view[i]` is the item of `base[i]` (i = row position in the possibly episode-filtered base dataset, as the
    stock sampler yields): the same keys, dtypes and shapes, e.g. for ACT with chunk C over a state-only set
    `observation.state` (14,) float32, `action` (C, 14) float32, `action_is_pad` (C,) bool, custom columns as
    0-d tensors, `index`/`episode_index`/... 0-d int64, `task` str; for Diffusion with n_obs_steps=2 also
    `observation.state` (2, 14) and `observation.state_is_pad` (2,). In mode "all" the values equal the stock
    ones exactly. In "labels" / "weighted", for the `action` window only: a target at row j of frame i is
    valid iff j lies in the contiguous `expert_labeled` run containing i (within the episode); other targets
    are padding (`action_is_pad=True`) and hold the nearest label of the run (clamped, like LeRobot's
    episode-end padding). For an unlabelled frame every target is padding (it is never sampled there).
    With `relative_actions=True` the items are the same and `view.meta.stats["action"]` are the stats of relative
    chunks (`action[t+k] - observation.state[t]` off the grippers), which the policy's preprocessor then trains on.

    Non-camera columns live in memory as (N, *shape) tensors (a few MB per 100k frames of 14-D state); camera
    features (image or video) and image transforms still go through the base dataset's reader, so this view
    only accelerates low-dim data. Attributes the trainer reads (`meta`, `num_frames`, `num_episodes`,
    `episodes`, `absolute_to_relative_idx`, `features`, `fps`, ...) are the base dataset's.
    """

    def __init__(self, base, config: TrainingViewConfig | None = None, *, relative_actions: bool = False):
        from lerobot.datasets.feature_utils import get_delta_indices

        self.base = base
        self.config = config or TrainingViewConfig()
        hf = base.hf_dataset
        n = len(hf)
        self._n = n
        meta = base.meta
        self._camera_keys = set(meta.camera_keys)
        sample = hf[0]  # decoded by LeRobot's own transform → the exact per-frame dtype/shape of each key
        self._row_keys = [k for k, v in sample.items() if isinstance(v, torch.Tensor) and k not in self._camera_keys]
        table = hf.with_format("numpy", columns=self._row_keys)[:]
        self._columns: dict[str, torch.Tensor] = {}
        for key in self._row_keys:
            ref = sample[key]
            arr = np.asarray(table[key]).reshape(n, *ref.shape)
            self._columns[key] = torch.from_numpy(np.ascontiguousarray(arr)).to(ref.dtype)
        self._tasks = list(meta.tasks.index)

        # Episode bounds in row space; rows of one episode must be contiguous and in frame order (they are in
        # LeRobot v3 files). Checked because every window below relies on it.
        index = self._columns["index"].numpy().astype(np.int64)
        episode = self._columns["episode_index"].numpy().astype(np.int64)
        brk = np.ones(n, dtype=bool)
        brk[1:] = episode[1:] != episode[:-1]
        if np.any(np.diff(index)[~brk[1:]] != 1):
            raise DatasetMismatchError("Frames of an episode are not contiguous in the dataset's rows")
        starts = np.flatnonzero(brk)
        ends = np.append(starts[1:], n)
        seg = np.cumsum(brk) - 1
        if len(np.unique(episode[starts])) != len(starts):
            raise DatasetMismatchError("An episode's frames are split across non-adjacent rows")
        self.ep_start = starts[seg].astype(np.int64)
        self.ep_end = ends[seg].astype(np.int64)

        self.expert_labeled = self._flag(EXPERT_LABELED)
        self.intervention = self._flag(INTERVENTION)
        self.dagger_round = self._columns[DAGGER_ROUND].numpy().astype(np.int64) if DAGGER_ROUND in self._columns else None
        if self.config.masks_unlabeled:
            if self.expert_labeled is None:
                raise DatasetMismatchError(
                    f"mode={self.config.mode!r} needs the per-frame column {EXPERT_LABELED!r}, which "
                    f"{meta.repo_id!r} lacks (features: {sorted(meta.features)})"
                )
            self.label_start, self.label_end = _runs(self.expert_labeled, self.ep_start, self.ep_end)
            # Fail here, not later inside train() when the sampler is built.
            needs = [INTERVENTION] if self.config.mode == "weighted" else []
            needs += [DAGGER_ROUND] if self.config.recency_decay is not None else []
            lacking = [k for k in needs if k not in self._columns]
            if lacking:
                raise DatasetMismatchError(
                    f"mode={self.config.mode!r} (recency_decay={self.config.recency_decay}) needs the per-frame "
                    f"column(s) {lacking}, which {meta.repo_id!r} lacks"
                )
        else:
            self.label_start, self.label_end = self.ep_start, self.ep_end

        delta_ts = base.delta_timestamps or {}
        self.delta_indices = {k: np.asarray(v, dtype=np.int64) for k, v in get_delta_indices(delta_ts, meta.fps).items()}
        self._ep_start_t = torch.from_numpy(self.ep_start)
        self._ep_end_t = torch.from_numpy(self.ep_end)
        self._lab_start_t = torch.from_numpy(self.label_start)
        self._lab_end_t = torch.from_numpy(self.label_end)
        self._deltas_t = {k: torch.from_numpy(v) for k, v in self.delta_indices.items()}
        if relative_actions:
            self._use_relative_action_stats()

    def _use_relative_action_stats(self) -> None:
        """`self.meta`: a shallow copy of the base's whose `stats["action"]` are those of relative chunks.

        The trainer builds its normalizer from `dataset.meta.stats`; the chunks themselves are converted by the
        relative step in the policy's preprocessor (`lerobot_dagger.relative_actions`), not here.
        """
        from lerobot_dagger.relative_actions import relative_action_stats

        chunk = len(self.delta_indices.get(_ACTION, ()))
        if chunk < 1:
            raise ConfigError("relative actions need a policy that predicts an action chunk (action delta indices)")
        meta = copy.copy(self.base.meta)
        meta.stats = {**self.base.meta.stats, _ACTION: relative_action_stats(self.base.hf_dataset, meta.features, chunk)}
        self.meta = meta

    def _flag(self, key: str) -> np.ndarray | None:
        return self._columns[key].numpy().astype(bool).reshape(self._n) if key in self._columns else None

    # -- what the trainer reads off its dataset -------------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __getattr__(self, name: str):
        # Only reached for attributes not found normally: meta, episodes, num_frames, absolute_to_relative_idx...
        if name == "base":  # not yet set (unpickling): avoid infinite recursion
            raise AttributeError(name)
        return getattr(self.base, name)

    def frame_weights(self, drop_n_first_frames: int = 0, drop_n_last_frames: int = 0) -> np.ndarray:
        """(len(self),) float64 sampling weights of this view's frames (see `frame_weights`)."""
        return frame_weights(
            self.config,
            expert_labeled=self.expert_labeled,
            intervention=self.intervention,
            dagger_round=self.dagger_round,
            ep_start=self.ep_start,
            ep_end=self.ep_end,
            drop_n_first_frames=drop_n_first_frames,
            drop_n_last_frames=drop_n_last_frames,
        )

    # -- items ------------------------------------------------------------------------------------------------
    def __getitem__(self, idx: int) -> dict:
        idx = int(idx)
        if idx < 0:
            idx += self._n
        if not 0 <= idx < self._n:
            raise IndexError(f"TrainingView index {idx} out of range [0, {self._n})")
        item = {key: col[idx] for key, col in self._columns.items()}
        s, e = self._ep_start_t[idx], self._ep_end_t[idx]
        for key, deltas in self._deltas_t.items():
            if key in self._camera_keys:
                continue  # windows of camera keys come from the base reader below
            q = idx + deltas
            lo, hi = s, e
            if key == _ACTION and self.config.masks_unlabeled:
                lo, hi = self._lab_start_t[idx], self._lab_end_t[idx]
                if hi <= lo:  # unlabelled frame: everything is padding, values as stock
                    item[f"{key}_is_pad"] = torch.ones(len(deltas), dtype=torch.bool)
                    item[key] = self._columns[key][q.clamp(s, e - 1)]
                    continue
            item[f"{key}_is_pad"] = (q < lo) | (q >= hi)
            item[key] = self._columns[key][q.clamp(lo, hi - 1)]
        if self._camera_keys:
            # Images (and their windows) are decoded by LeRobot's reader, exactly as in the stock path.
            base_item = self.base[idx]
            for key in self._camera_keys:
                item[key] = base_item[key]
                if f"{key}_is_pad" in base_item:
                    item[f"{key}_is_pad"] = base_item[f"{key}_is_pad"]
        item["task"] = self._tasks[int(item["task_index"])]
        return item


# --------------------------------------------------------------------------------------------------------------
# Injection into lerobot_train.train
# --------------------------------------------------------------------------------------------------------------
_HOOK_LOCK = threading.Lock()


@dataclass
class _RunState:
    """What the hooks saw during one `train()` call."""

    view: TrainingView | None = None
    sampler: WeightedFrameSampler | None = None
    losses: list[float] = field(default_factory=list)


@contextlib.contextmanager
def _trainer_hooks(view_config: TrainingViewConfig, relative_actions: bool = False) -> Iterator[_RunState]:
    """Swap `make_train_eval_datasets`, `EpisodeAwareSampler`, `update_policy` (and `make_pre_post_processors`)
    in `lerobot_train` for one call.

    `lerobot.scripts.lerobot_train.train` (0.6.1) resolves these three names in its module globals when it
    runs, so replacing the module attributes changes what that call uses without forking the trainer:
      * `make_train_eval_datasets(cfg)` → the stock function, its train dataset wrapped in a `TrainingView`
        (the eval split, if any, stays stock);
      * `EpisodeAwareSampler(from, to, episode_indices_to_use=, drop_n_last_frames=, shuffle=, seed=, ...)`
        → a `WeightedFrameSampler` over the view's frame weights, honouring the drop counts and the seed;
      * `update_policy(...)` → the stock function, then the step's loss is recorded (for `TrainResult`);
      * with `relative_actions`, `make_pre_post_processors(...)` → the stock pipelines plus LeRobot's relative /
        absolute action steps (`lerobot_dagger.relative_actions.add_relative_steps`), so training converts each
        chunk and every checkpoint `train()` saves carries the conversion.
    The originals are restored on exit, also on exceptions. Not re-entrant: concurrent training runs in one
    process would see each other's hooks, so a second entry raises.
    """
    import lerobot
    import lerobot.scripts.lerobot_train as lt

    names = ("make_train_eval_datasets", "EpisodeAwareSampler", "update_policy", "make_pre_post_processors")
    missing = [n for n in names if not hasattr(lt, n)]
    if missing:
        raise RuntimeError(
            f"lerobot {lerobot.__version__}: lerobot.scripts.lerobot_train has no {missing}; lerobot_dagger.training "
            f"injects its dataset view and sampler through these names and is written for lerobot {PINNED_LEROBOT_VERSION}"
        )
    if lerobot.__version__ != PINNED_LEROBOT_VERSION:
        warnings.warn(
            f"lerobot_dagger.training hooks into lerobot {PINNED_LEROBOT_VERSION}'s trainer; found {lerobot.__version__}",
            stacklevel=3,
        )
    if not _HOOK_LOCK.acquire(blocking=False):
        raise RuntimeError("Another train_policy call is running in this process; runs cannot overlap")
    originals = {n: getattr(lt, n) for n in names}
    state = _RunState()

    def make_train_eval_datasets(cfg):
        dataset, eval_dataset = originals["make_train_eval_datasets"](cfg)
        state.view = TrainingView(dataset, view_config, relative_actions=relative_actions)
        return state.view, eval_dataset

    def episode_aware_sampler(*args, drop_n_first_frames: int = 0, drop_n_last_frames: int = 0, seed: int = 0, **kwargs):
        if state.view is None:
            raise RuntimeError("The trainer built its sampler before its dataset; lerobot_train changed")
        weights = state.view.frame_weights(drop_n_first_frames, drop_n_last_frames)
        state.sampler = WeightedFrameSampler(weights, seed=seed)
        logger.info(
            "lerobot-dagger view: mode=%s, %d of %d frames sampled (weights min %.3g max %.3g)",
            view_config.mode, len(state.sampler), len(weights), weights[weights > 0].min(), weights.max(),
        )
        return state.sampler

    def update_policy(train_metrics, *args, **kwargs):
        out = originals["update_policy"](train_metrics, *args, **kwargs)
        state.losses.append(float(out[0].loss.val))
        return out

    def make_pre_post_processors(*args, **kwargs):
        preprocessor, postprocessor = originals["make_pre_post_processors"](*args, **kwargs)
        if relative_actions:
            if state.view is None:
                raise RuntimeError("The trainer built its processors before its dataset; lerobot_train changed")
            from lerobot_dagger.relative_actions import add_relative_steps

            add_relative_steps(preprocessor, postprocessor, state.view.meta.features[_ACTION]["names"])
        return preprocessor, postprocessor

    try:
        lt.make_train_eval_datasets = make_train_eval_datasets
        lt.EpisodeAwareSampler = episode_aware_sampler
        lt.update_policy = update_policy
        lt.make_pre_post_processors = make_pre_post_processors
        yield state
    finally:
        for n, fn in originals.items():
            setattr(lt, n, fn)
        _HOOK_LOCK.release()


@contextlib.contextmanager
def _plain_argv() -> Iterator[None]:
    """`TrainPipelineConfig.validate()` re-reads `sys.argv` for `--policy.path` / `--config_path`: hide ours."""
    saved = sys.argv
    sys.argv = saved[:1] or ["lerobot-dagger"]
    try:
        yield
    finally:
        sys.argv = saved


# --------------------------------------------------------------------------------------------------------------
# Dataset / checkpoint resolution
# --------------------------------------------------------------------------------------------------------------
def _check_dataset_root(root: Path) -> None:
    if not (root / "meta" / "info.json").is_file():
        raise DatasetNotFoundError(f"No LeRobot dataset at {root} (missing {root / 'meta' / 'info.json'})")
    if not any((root / "data").rglob("*.parquet")):
        raise DatasetNotFoundError(f"Dataset at {root} has no data files under {root / 'data'} (not finalized?)")


def episodes_for_rounds(dataset_root: str | Path, rounds: Sequence[int] | None) -> list[int] | None:
    """Episode indices of `dataset_root` whose `dagger_round` is in `rounds` (sorted); None if `rounds` is None.

    Uses the dataset's episode table (`lerobot_dagger.rounds.read_episode_table`: the sidecar, or the table derived
    from the per-frame columns when there is none). Raises `DatasetMismatchError` if the dataset has
    no `dagger_round` column and `ConfigError` (naming the rounds present) if no episode matches.
    """
    if rounds is None:
        return None
    from lerobot_dagger import rounds as rounds_table

    root = Path(dataset_root)
    _check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    if DAGGER_ROUND not in info["features"]:
        raise DatasetMismatchError(f"Dataset {root} has no {DAGGER_ROUND!r} column; cannot select rounds {list(rounds)}")
    with warnings.catch_warnings():  # a dataset without the sidecar: the table derived from the frames is exact
        warnings.simplefilter("ignore")
        table = rounds_table.read_episode_table(root)
    selected = rounds_table.episodes_for_rounds(table, rounds)
    if not selected:
        present = sorted({int(r) for r in table["dagger_round"]})
        raise ConfigError(f"rounds={sorted({int(r) for r in rounds})} selects no episode of {root}; rounds present: {present}")
    return selected


def _resolve_checkpoint(path: str | Path) -> Path:
    """A `pretrained_model` folder from a pretrained_model folder, a checkpoint step folder or a run folder."""
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand.resolve()
    raise CheckpointNotFoundError(
        f"No policy checkpoint at {p}: expected config.json + model.safetensors in it, in its pretrained_model/, "
        f"or in checkpoints/last/pretrained_model/"
    )


# --------------------------------------------------------------------------------------------------------------
# The Python entry point
# --------------------------------------------------------------------------------------------------------------
@functools.cache
def video_backend() -> str:
    """"torchcodec" where it loads, else "pyav"; decided once per process.

    LeRobot's own default (`get_safe_default_video_backend`) decides the same but logs torchcodec's whole
    multi-line load error every time a dataset config or dataset is built, i.e. every round.
    """
    try:
        importlib.import_module("torchcodec")
        return "torchcodec"
    except (ImportError, OSError, RuntimeError):
        return "pyav"


def make_train_config(
    dataset_root: Path,
    *,
    repo_id: str,
    policy: PreTrainedConfig,
    output_dir: Path,
    steps: int,
    batch_size: int,
    episodes: list[int] | None,
    seed: int,
    num_workers: int,
    log_freq: int,
    save_freq: int,
    job_name: str | None = None,
    scheduler: LRSchedulerConfig | None = None,
):
    """The `TrainPipelineConfig` `train_policy` hands to LeRobot: local root, no env eval, no Hub, no wandb.

    Exposed so that a stock `lerobot_train.train(cfg)` run (e.g. the speed benchmark's baseline) uses exactly
    the same settings. `policy` is used as is (set `push_to_hub=False` on it yourself). `scheduler` (a LeRobot
    `LRSchedulerConfig`) replaces the policy's scheduler preset (ACT has none: a constant LR) and keeps its
    optimizer preset (`use_policy_training_preset=False` with `policy.get_optimizer_preset()`).
    """
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    presets = {}
    if scheduler is not None:
        presets = dict(use_policy_training_preset=False, optimizer=policy.get_optimizer_preset(), scheduler=scheduler)
    return TrainPipelineConfig(
        **presets,
        dataset=DatasetConfig(repo_id=repo_id, root=str(dataset_root), episodes=episodes, video_backend=video_backend()),
        policy=policy,
        output_dir=Path(output_dir),
        job_name=job_name,
        seed=seed,
        num_workers=num_workers,
        batch_size=batch_size,
        steps=steps,
        env_eval_freq=0,  # sim evaluation is the caller's business (lerobot_dagger's own eval loop)
        log_freq=log_freq,
        save_freq=save_freq,
        save_checkpoint=True,
    )


def train_policy(
    dataset_root: str | Path,
    *,
    repo_id: str,
    policy: PreTrainedConfig,
    output_dir: str | Path,
    steps: int,
    batch_size: int,
    rounds: list[int] | None = None,
    view: TrainingViewConfig | None = None,
    init_from: str | Path | None = None,
    seed: int = 0,
    num_workers: int = 0,
    log_freq: int = 100,
    save_freq: int = 0,
    scheduler: LRSchedulerConfig | None = None,
    relative_actions: bool = False,
) -> TrainResult:
    """Train `policy` on a local LeRobot dataset with LeRobot's own trainer and an intervention-aware view.

    Args:
        dataset_root: folder of the LeRobotDataset v3 (holding meta/, data/); read offline, never downloaded.
        repo_id: the dataset's repo id (a label; nothing is fetched).
        policy: a stock policy config, e.g. `ACTConfig(...)` / `DiffusionConfig(...)`. Copied, never mutated;
            `push_to_hub` is forced to False. Its `device` decides where training runs.
        output_dir: run folder; must not exist. Checkpoints go to `<output_dir>/checkpoints/<step>/`.
        steps: optimizer steps (>= 1). batch_size: frames per step (>= 1).
        rounds: train only on episodes whose `dagger_round` is in this list; None = all episodes.
        view: frame selection / masking / weighting (default: mode "all").
        init_from: warm start: the previous round's checkpoint (a `pretrained_model` folder, a checkpoint step
            folder or a run folder → its `checkpoints/last`). Weights and processors come from it, the
            normalization stats are replaced by this dataset's `meta/stats.json` (LeRobot's behaviour for a
            non-resume run); the optimizer starts fresh. Its policy type must equal `policy.type` and its
            architecture must match `policy` (loading fails otherwise). None = from scratch.
        seed: seeds LeRobot's `set_seed` (weights init, dropout, VAE noise) and the sampler order.
        num_workers: DataLoader workers (0 is fastest on 2 cores with this view).
        log_freq: steps between LeRobot's log lines (loss, timings); the tqdm bar shows every step.
        save_freq: steps between intermediate checkpoints; <= 0 saves only the final one.
        scheduler: a LeRobot `LRSchedulerConfig` (e.g. `CosineDecayWithWarmupSchedulerConfig`) used instead of the
            policy's scheduler preset, with the policy's optimizer preset; None = the policy's presets.
        relative_actions: train ACT on action chunks relative to the state they start from (grippers absolute),
            with checkpoints whose processors convert back (`lerobot_dagger.relative_actions`; run them with
            `lerobot_dagger.collect.PolicyRunner`, which anchors each chunk at its first state). A warm start
            keeps the setting of the checkpoint it starts from.

    Returns:
        `TrainResult` with the final `pretrained_model` folder, steps, seconds and the training loss.

    Raises:
        DatasetNotFoundError: no dataset at `dataset_root`.
        CheckpointNotFoundError: `init_from` holds no checkpoint.
        ConfigError: a bad argument (steps, batch size, rounds that select nothing, policy type mismatch).
        DatasetMismatchError: the mode / rounds need columns the dataset lacks.
        FileExistsError: `output_dir` exists.
    """
    import lerobot.scripts.lerobot_train as lt

    view = view or TrainingViewConfig()
    root = Path(dataset_root).expanduser().resolve()
    output_dir = Path(output_dir).expanduser().resolve()
    _check_dataset_root(root)
    for name, value in (("steps", steps), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"{name}={value!r} is invalid; expected an integer >= 1")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
        raise ConfigError(f"num_workers={num_workers!r} is invalid; expected an integer >= 0")
    if not isinstance(policy, PreTrainedConfig):
        raise ConfigError(f"policy={policy!r} is invalid; expected a lerobot PreTrainedConfig (e.g. ACTConfig)")
    if output_dir.exists():
        raise FileExistsError(f"output_dir {output_dir} already exists; pick a new folder per training run")
    episodes = episodes_for_rounds(root, rounds)

    policy = copy.deepcopy(policy)  # make_policy writes input/output features into it
    policy.push_to_hub = False  # the default True would push (and fail without repo_id) at the end of train()
    if init_from is not None:
        ckpt = _resolve_checkpoint(init_from)
        ckpt_type = json.loads((ckpt / "config.json").read_text()).get("type")
        if ckpt_type != policy.type:
            raise ConfigError(f"init_from={str(ckpt)!r} holds a {ckpt_type!r} policy but policy.type is {policy.type!r}")
        if checkpoint_uses_relative_actions(ckpt) != relative_actions:
            raise ConfigError(
                f"init_from={str(ckpt)!r} was trained with relative_actions={not relative_actions} but "
                f"relative_actions={relative_actions}; a warm start keeps the checkpoint's action representation"
            )
        policy.pretrained_path = ckpt
    else:
        policy.pretrained_path = None
    if relative_actions and (policy.type != "act" or getattr(policy, "temporal_ensemble_coeff", None) is not None):
        raise ConfigError(
            f"relative_actions=True needs an ACT policy without temporal ensembling (chunks are executed whole); got "
            f"policy.type={policy.type!r}, temporal_ensemble_coeff={getattr(policy, 'temporal_ensemble_coeff', None)}"
        )
    if policy.type == "diffusion" and view.masks_unlabeled and not getattr(policy, "do_mask_loss_for_padding", False):
        logger.warning(
            "Diffusion with mode=%r and do_mask_loss_for_padding=False: targets past a labelled segment are "
            "trained on (as repeated last labels); set policy.do_mask_loss_for_padding=True to mask them",
            view.mode,
        )

    cfg = make_train_config(
        root, repo_id=repo_id, policy=policy, output_dir=output_dir, steps=steps, batch_size=batch_size,
        episodes=episodes, seed=seed, num_workers=num_workers, log_freq=log_freq, save_freq=save_freq,
        job_name=f"dagger_{policy.type}_{view.mode}", scheduler=scheduler,
    )
    logger.info(
        "Training %s on %s (rounds=%s, %s episodes), mode=%s, %d steps × batch %d → %s",
        policy.type, root, rounds, "all" if episodes is None else len(episodes), view.mode, steps, batch_size, output_dir,
    )
    t0 = time.perf_counter()
    with _plain_argv(), _trainer_hooks(view, relative_actions) as state:
        lt.train(cfg)
    seconds = time.perf_counter() - t0

    checkpoint_dir = (output_dir / "checkpoints" / "last" / "pretrained_model").resolve()
    if not (checkpoint_dir / "model.safetensors").is_file():
        raise CheckpointNotFoundError(f"Training finished but wrote no checkpoint at {checkpoint_dir}")
    losses = tuple(state.losses)
    tail = losses[-min(10, len(losses)) :] if losses else (float("nan"),)
    result = TrainResult(
        checkpoint_dir=checkpoint_dir,
        steps=len(losses),
        seconds=seconds,
        final_loss=float(np.mean(tail)),
        losses=losses,
        num_frames=len(state.view) if state.view is not None else 0,
        num_sampled_frames=len(state.sampler) if state.sampler is not None else 0,
    )
    logger.info(
        "Trained %d steps in %.1f s (%.2f steps/s), final loss %.4f → %s",
        result.steps, seconds, result.steps / max(seconds, 1e-9), result.final_loss, checkpoint_dir,
    )
    return result


# --------------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------------
@dataclass
class TrainCLIConfig:
    """`lerobot-dagger train`: retrain a stock policy on chosen rounds of a DAgger dataset.

    Example:
        lerobot-dagger train --dataset_root=data/cube_dagger --policy.type=act --policy.dim_model=128 \\
          --policy.n_encoder_layers=2 --policy.chunk_size=20 --policy.n_action_steps=20 --policy.device=cpu \\
          --rounds='[0,1,2]' --view.mode=weighted --view.recency_decay=0.8 \\
          --init_from=outputs/round1 --output_dir=outputs/round2 --steps=3000 --batch_size=64
    """

    #: Folder of the LeRobotDataset v3 (meta/, data/).
    dataset_root: Path | None = None
    #: The policy to train (`--policy.type=act|diffusion` + any of its fields).
    policy: PreTrainedConfig | None = None
    #: New run folder (must not exist).
    output_dir: Path | None = None
    repo_id: str = "local/dagger"
    steps: int = 1000
    batch_size: int = 8
    #: Rounds to train on (`--rounds='[0,1]'`); unset = all.
    rounds: list[int] | None = None
    view: TrainingViewConfig = field(default_factory=TrainingViewConfig)
    #: Warm start checkpoint (pretrained_model / checkpoint step / run folder); unset = from scratch.
    init_from: Path | None = None
    seed: int = 0
    num_workers: int = 0
    log_freq: int = 100
    save_freq: int = 0
    #: LR schedule instead of the policy's preset (ACT: constant), e.g.
    #: `--scheduler.type=cosine_decay_with_warmup --scheduler.num_warmup_steps=100 --scheduler.num_decay_steps=3000
    #: --scheduler.peak_lr=1e-3 --scheduler.decay_lr=1e-5`; unset = the policy's presets.
    scheduler: LRSchedulerConfig | None = None
    #: ACT only: train on action chunks relative to their first state (grippers absolute); checkpoints convert back.
    relative_actions: bool = False


def _cli_main(cfg: TrainCLIConfig) -> TrainResult:
    missing = [name for name in ("dataset_root", "policy", "output_dir") if getattr(cfg, name) is None]
    if missing:
        raise ConfigError(f"lerobot-dagger train needs {', '.join('--' + m for m in missing)} (e.g. --policy.type=act)")
    result = train_policy(
        cfg.dataset_root,
        repo_id=cfg.repo_id,
        policy=cfg.policy,
        output_dir=cfg.output_dir,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        rounds=cfg.rounds,
        view=cfg.view,
        init_from=cfg.init_from,
        seed=cfg.seed,
        num_workers=cfg.num_workers,
        log_freq=cfg.log_freq,
        save_freq=cfg.save_freq,
        scheduler=cfg.scheduler,
        relative_actions=cfg.relative_actions,
    )
    print(json.dumps({k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(result).items() if k != "losses"}))
    return result


def main() -> int:
    """Console entry of `lerobot-dagger train` (parses `sys.argv` with draccus via `parser.wrap()`)."""
    from lerobot.configs import parser
    from lerobot.utils.import_utils import register_third_party_plugins

    import lerobot.policies  # noqa: F401  (registers act / diffusion / ... as --policy.type choices)

    register_third_party_plugins()
    logging.basicConfig(level=logging.INFO)
    # parser.wrap reads the config class off the first parameter's annotation, which must be the class itself
    # (this module's annotations are strings under `from __future__ import annotations`).
    _cli_main.__annotations__["cfg"] = TrainCLIConfig
    parser.wrap()(_cli_main)()
    return 0
