"""The frames a gate is fit on: the aggregate's states with the expert's label, what was executed, and the new
policy's own proposal (and doubt) at each of them.

Gates are fit after a round's policy is trained, on the frames it was trained on (rounds 0..r), so their
thresholds describe the policy that will act next: discrepancy = ‖π(s) − a*(s)‖ (L2 over the 14 action dims, the
unit of `hg_dagger`'s gate) with a*(s) the recorded expert label. On its own training frames π_r is closer to the
labels than on the states it meets when it acts, so with `CrossFitSettings.folds` = K ≥ 2 the discrepancy is
cross-fitted: the episodes are split into K folds (episode index mod K, the same split every round) and each
fold's frames get the proposal of a policy trained on the other folds only (`gate_training.train_folds`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import schema
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.provenance import read_episode_table, read_info

#: Observation keys the gate networks read, in this order, where the dataset has them.
GATE_FEATURE_KEYS = (schema.OBS_STATE, schema.OBS_ENV_STATE)
_BATCH = 512


@dataclass
class CrossFitSettings:
    """Where the discrepancies a gate is fit on come from (`--strategy.cross_fit.*`)."""

    # 0: the round's policy on the frames it was trained on (in-sample). K >= 2: K more policies per round, fold k's
    # trained (LeRobot's trainer, the round's steps) on the episodes outside fold k, propose on fold k's frames.
    folds: int = 0
    # Each fold policy trains this fraction of the round's steps (`train.steps`, or `train.round_steps` when
    # warm-started from the previous round's fold policy), rounded up: the folds' cost against the policy's.
    steps_fraction: float = 1.0

    def validate(self) -> None:
        if not isinstance(self.folds, int) or isinstance(self.folds, bool) or self.folds < 0 or self.folds == 1:
            raise ConfigError(f"cross_fit.folds={self.folds!r} is invalid; expected 0 (in-sample) or an integer >= 2")
        fraction = self.steps_fraction
        if isinstance(fraction, bool) or not isinstance(fraction, int | float) or not 0 < fraction <= 1:
            raise ConfigError(f"cross_fit.steps_fraction={fraction!r} is invalid; expected a number in (0, 1]")

    def fold_steps(self, steps: int) -> int:
        """Optimizer steps of a fold policy whose round trains `steps`."""
        return max(1, math.ceil(round(steps * self.steps_fraction, 6)))  # round: 0.07 · 1500 is 105.00000000000001


def fold_of(episodes, folds: int) -> np.ndarray:
    """Fold of each episode index (episode mod `folds`): fixed across rounds, so a warm-started fold policy never
    trains on its own fold."""
    return np.asarray(episodes, dtype=np.int64) % folds


@dataclass
class FrameSet:
    """Frames of the aggregate (N rows, ordered by episode then frame).

    Attributes:
        episode, frame_index, round: (N,) int64 indices.
        features: (N, F) float32, `feature_keys` concatenated.
        expert: (N, 14) the expert's label (NaN where none was recorded).
        executed: (N, 14) the executed action.
        proposal: (N, 14) the new policy's first action at the frame.
        heldout_proposal: (N, 14) with cross-fitting, the first action of the fold policy not trained on the
            frame's episode; None in-sample.
        intervention: (N,) bool; last: (N,) bool, the episode's last frame; success: (N,) bool, its episode's.
        doubt: (N,) the new policy's doubt (None when the strategy uses none).
    """

    episode: np.ndarray
    frame_index: np.ndarray
    round: np.ndarray
    feature_keys: list[str]
    features: np.ndarray
    expert: np.ndarray
    executed: np.ndarray
    proposal: np.ndarray
    intervention: np.ndarray
    last: np.ndarray
    success: np.ndarray
    doubt: np.ndarray | None = None
    heldout_proposal: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.episode)

    @property
    def labeled(self) -> np.ndarray:
        """(N,) bool: frames with an expert label."""
        return np.isfinite(self.expert).all(axis=1)

    @property
    def discrepancy(self) -> np.ndarray:
        """(N,) the discrepancy thresholds are fit on: ‖heldout_proposal − expert‖ when cross-fitted, else
        `in_sample_discrepancy` (NaN where there is no label)."""
        if self.heldout_proposal is None:
            return self.in_sample_discrepancy
        return np.linalg.norm(self.heldout_proposal - self.expert, axis=1)

    @property
    def in_sample_discrepancy(self) -> np.ndarray:
        """(N,) ‖proposal − expert‖: the new policy on frames it was trained on (NaN where there is no label)."""
        return np.linalg.norm(self.proposal - self.expert, axis=1)

    def next_rows(self) -> np.ndarray:
        """(N,) index of each frame's successor (itself on an episode's last frame)."""
        idx = np.arange(len(self)) + 1
        idx[self.last] = np.flatnonzero(self.last)
        return idx


def _stack(column: pd.Series) -> np.ndarray:
    return np.stack(column.to_numpy()).astype(np.float32)


def read_frames(root: Path, episodes: list[int], keys: list[str]) -> pd.DataFrame:
    """The per-frame `keys` (+ episode_index, frame_index) of `episodes`, ordered by episode and frame."""
    files = sorted((Path(root) / "data").rglob("*.parquet"))
    cols = ["episode_index", "frame_index", *keys]
    df = pd.concat([pd.read_parquet(p, columns=cols) for p in files])
    df = df[df["episode_index"].isin(episodes)]
    return df.sort_values(["episode_index", "frame_index"]).reset_index(drop=True)


def first_actions(policy, inputs: dict[str, np.ndarray], rows: np.ndarray | None = None) -> np.ndarray:
    """(R, 14): `policy`'s (a `PolicyRunner`) first action at `rows` of `inputs` (key → (N, ...) arrays; all N rows
    by default), in batches."""
    rows = np.arange(len(next(iter(inputs.values())))) if rows is None else rows
    return np.concatenate([policy.first_actions({k: v[rows[i:i + _BATCH]] for k, v in inputs.items()})
                           for i in range(0, len(rows), _BATCH)])


def heldout_proposals(folds: list, inputs: dict[str, np.ndarray], episodes: np.ndarray) -> np.ndarray:
    """(N, 14): at each row of `inputs`, the first action of the fold policy (`folds[k]`, a `PolicyRunner`) that did
    not train on the row's episode (`episodes`, (N,), `fold_of`)."""
    fold = fold_of(episodes, len(folds))
    out = np.empty((len(fold), schema.ACTION_DIM), np.float64)
    for k, fold_policy in enumerate(folds):
        rows = np.flatnonzero(fold == k)
        if len(rows):
            out[rows] = first_actions(fold_policy, inputs, rows)
    return out


def load_frame_set(root: Path, episodes: list[int], policy, doubt=None, folds=None) -> FrameSet:
    """The `FrameSet` of `episodes`, with `policy`'s (a `PolicyRunner`) proposals, with `doubt` (a
    `doubt.DoubtEstimator`) its doubts, and with `folds` (K `PolicyRunner`s, fold k's not trained on the
    episodes of `fold_of(·, K) == k`) the held-out proposals. The policy's inputs must be state vectors (gates on
    camera policies read the state, but the proposals would need decoded video: refused with a `ConfigError`)."""
    images = [k for k in policy.input_keys if k.startswith(schema.OBS_IMAGES)]
    if images:
        raise ConfigError(f"gated strategies fit their gates on state observations; the policy reads {images}")
    info_features = set(read_info(Path(root))["features"])
    feature_keys = [k for k in GATE_FEATURE_KEYS if k in info_features]
    keys = sorted({*feature_keys, *policy.input_keys, schema.EXPERT_ACTION, schema.EXECUTED_ACTION,
                   schema.INTERVENTION, schema.DAGGER_ROUND} & set(info_features))
    df = read_frames(root, episodes, keys)
    table = read_episode_table(root).set_index("episode_index")
    ep = df["episode_index"].to_numpy(np.int64)
    n = len(df)
    nan = np.full((n, schema.ACTION_DIM), np.nan, np.float32)
    inputs = policy.windows({k: _stack(df[k]) for k in policy.input_keys}, ep)  # (N, [n_obs_steps,] ...)
    proposal = first_actions(policy, inputs)
    heldout = heldout_proposals(folds, inputs, ep) if folds else None
    doubts = None
    if doubt is not None:
        doubt.reset(0)
        doubts = np.concatenate([doubt.doubt({k: v[i:i + _BATCH] for k, v in inputs.items()})
                                 for i in range(0, n, _BATCH)])
    last = np.r_[ep[1:] != ep[:-1], True]
    success = table.loc[ep, "success"].fillna(False).astype(bool).to_numpy()
    return FrameSet(
        episode=ep, frame_index=df["frame_index"].to_numpy(np.int64),
        round=df[schema.DAGGER_ROUND].to_numpy(np.int64).reshape(-1) if schema.DAGGER_ROUND in df else np.zeros(n, int),
        feature_keys=feature_keys, features=np.concatenate([_stack(df[k]) for k in feature_keys], axis=1),
        expert=_stack(df[schema.EXPERT_ACTION]) if schema.EXPERT_ACTION in df else nan,
        executed=_stack(df[schema.EXECUTED_ACTION]) if schema.EXECUTED_ACTION in df else nan,
        proposal=proposal,
        intervention=np.stack(df[schema.INTERVENTION].to_numpy()).reshape(-1).astype(bool)
        if schema.INTERVENTION in df else np.zeros(n, bool),
        last=last, success=success, doubt=doubts, heldout_proposal=heldout,
    )


def features_of(frame: dict[str, np.ndarray], feature_keys: list[str]) -> np.ndarray:
    """(F,) float32 gate input of one frame (observation keys → arrays), `feature_keys` concatenated."""
    return np.concatenate([np.asarray(frame[k], np.float32).reshape(-1) for k in feature_keys])
