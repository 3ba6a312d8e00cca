"""The frames a gate is fit on: the aggregate's states with the expert's label, what was executed, and the new
policy's own proposal (and doubt) at each of them.

Gates are fit after a round's policy is trained, on the frames it was trained on (rounds 0..r), so their
thresholds describe the policy that will act next: discrepancy = ‖π_r(s) − a*(s)‖ (L2 over the 14 action dims,
the unit of `hg_dagger`'s gate) with a*(s) the recorded expert label.
"""

from __future__ import annotations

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
class FrameSet:
    """Frames of the aggregate (N rows, ordered by episode then frame).

    Attributes:
        episode, frame_index, round: (N,) int64 indices.
        features: (N, F) float32, `feature_keys` concatenated.
        expert: (N, 14) the expert's label (NaN where none was recorded).
        executed: (N, 14) the executed action.
        proposal: (N, 14) the new policy's first action at the frame.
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

    def __len__(self) -> int:
        return len(self.episode)

    @property
    def labeled(self) -> np.ndarray:
        """(N,) bool: frames with an expert label."""
        return np.isfinite(self.expert).all(axis=1)

    @property
    def discrepancy(self) -> np.ndarray:
        """(N,) ‖proposal − expert‖ (NaN where there is no label)."""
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


def load_frame_set(root: Path, episodes: list[int], policy, doubt=None) -> FrameSet:
    """The `FrameSet` of `episodes`, with `policy`'s (a `PolicyRunner`) proposals and, with `doubt` (a
    `doubt.DoubtEstimator`), its doubts. The policy's inputs must be state vectors (gates on camera policies read
    the state, but the proposals would need decoded video: refused with a `ConfigError`)."""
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
    inputs = {k: _stack(df[k]) for k in policy.input_keys}
    proposal = np.concatenate([policy.first_actions({k: v[i:i + _BATCH] for k, v in inputs.items()})
                               for i in range(0, n, _BATCH)])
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
        last=last, success=success, doubt=doubts,
    )


def features_of(frame: dict[str, np.ndarray], feature_keys: list[str]) -> np.ndarray:
    """(F,) float32 gate input of one frame (observation keys → arrays), `feature_keys` concatenated."""
    return np.concatenate([np.asarray(frame[k], np.float32).reshape(-1) for k in feature_keys])
