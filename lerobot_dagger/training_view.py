"""What LeRobot's trainer sees of a DAgger dataset: which frames it samples and which chunk targets count.

* `TrainingView` wraps the (round-filtered) `LeRobotDataset` the trainer builds. It serves every non-camera
  feature, the delta-timestamp windows (`action` chunk, `observation.*` history) and their `<key>_is_pad` masks
  from in-memory tensors (LeRobot's per-sample HF-datasets path is ~40% of a CPU step for state-only data);
  camera features, if any, still come from the base dataset. In the "labels" / "weighted" modes it also marks
  as padding every `action` target outside the contiguous expert-labelled run that contains the sampled frame,
  so ACT's masked L1 (and Diffusion's, with `do_mask_loss_for_padding=True`) ignores them. Masked targets hold
  the nearest label of the run (like LeRobot's episode-end padding), never an autonomous action.
* `WeightedFrameSampler` replaces `EpisodeAwareSampler`: per-frame weights (`frame_weights`: 0 for frames without
  a label in the "labels" / "weighted" modes, ×`onset_weight` within `onset_window` steps after each correction
  onset in "weighted" / "all_weighted", a recency factor per round), deterministic from `(seed, epoch)`, with
  the same `__iter__` / `__len__` / `set_epoch` / `state_dict` / `load_state_dict` interface the trainer uses
  (resume included).

The policies stay stock `act` / `diffusion`; `training.train_policy` puts these in place of the trainer's own
(`lerobot_compat.trainer`).
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from lerobot_dagger.config import TrainingViewConfig
from lerobot_dagger.errors import ConfigError, DatasetMismatchError
from lerobot_dagger.relative_actions import relative_action_stats
from lerobot_dagger.schema import ACTION, CONTROL_SOURCE, DAGGER_ROUND, EXPERT_LABELED, INTERVENTION, ControlSource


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


def _next_flagged(flags: np.ndarray, ep_end: np.ndarray) -> np.ndarray:
    """(N,) int64: the first row j >= i of frame i's episode with `flags[j]`, or the episode's end if none."""
    n = len(flags)
    idx = np.where(flags, np.arange(n, dtype=np.int64), n)
    nxt = np.minimum.accumulate(idx[::-1])[::-1]
    return np.minimum(nxt, ep_end)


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
        the "labels" weights × `onset_weight` in the onset windows × recency factor; "all_weighted" 1 ×
        `onset_weight` in the onset windows.
    """
    n = len(ep_start)
    w = np.ones(n, dtype=np.float64)
    if config.mode in ("labels", "weighted"):
        if expert_labeled is None:
            raise DatasetMismatchError(f"mode={config.mode!r} needs the per-frame column {EXPERT_LABELED!r}")
        w *= expert_labeled.astype(bool)
    if config.mode in ("weighted", "all_weighted"):
        if intervention is None:
            raise DatasetMismatchError(f"mode={config.mode!r} needs the per-frame column {INTERVENTION!r}")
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
    valid iff j lies in the contiguous `expert_labeled` run containing i (within the episode) and, where the
    dataset has `control_source`, no step in [i, j) was executed by the learner (the label at j is then the
    expert's own continuation from frame i, which an open-loop chunk can follow; under β-mixing the learner's
    steps in between make later labels corrections of deviations the chunk would not cause); other targets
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
        #: (N,) episode index of each row
        self.episode_index = episode
        self.ep_start = starts[seg].astype(np.int64)
        self.ep_end = ends[seg].astype(np.int64)

        #: (N,) bool: the frame's `action` is a training target of the label modes: an expert label, or the
        #: demonstrator's action of a frame imported from a dataset another tool recorded (`control_source=dataset`,
        #: which claims no label of the plugin's expert)
        self.expert_labeled = self._flag(EXPERT_LABELED)
        control = self._columns.get(CONTROL_SOURCE)
        if self.expert_labeled is not None and control is not None:
            self.expert_labeled |= control.numpy().reshape(self._n) == int(ControlSource.DATASET)
        self.intervention = self._flag(INTERVENTION)
        rounds = self._columns.get(DAGGER_ROUND)
        self.dagger_round = None if rounds is None else rounds.numpy().astype(np.int64)
        if self.config.masks_unlabeled:
            if self.expert_labeled is None:
                raise DatasetMismatchError(
                    f"mode={self.config.mode!r} needs the per-frame column {EXPERT_LABELED!r}, which "
                    f"{meta.repo_id!r} lacks (features: {sorted(meta.features)})"
                )
            self.label_start, self.label_end = _runs(self.expert_labeled, self.ep_start, self.ep_end)
            if control is not None:  # a chunk's target at j counts only if the expert drove every step from i to j
                policy_acted = control.numpy().reshape(self._n) == int(ControlSource.POLICY)
                self.label_end = np.minimum(self.label_end, _next_flagged(policy_acted, self.ep_end) + 1)
            # Fail here, not later inside train() when the sampler is built.
            needs = [INTERVENTION] if self.config.mode in ("weighted", "all_weighted") else []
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
        self.delta_indices = {
            k: np.asarray(v, dtype=np.int64) for k, v in get_delta_indices(delta_ts, meta.fps).items()
        }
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
        chunk = len(self.delta_indices.get(ACTION, ()))
        if chunk < 1:
            raise ConfigError("relative actions need a policy that predicts an action chunk (action delta indices)")
        meta = copy.copy(self.base.meta)
        meta.stats = {**self.base.meta.stats, ACTION: relative_action_stats(self.base.hf_dataset, meta.features, chunk)}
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
            if key == ACTION and self.config.masks_unlabeled:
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
