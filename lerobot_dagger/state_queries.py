"""State queries: states a learner visited, saved with its rollout and labelled afterwards by the expert.

The label-budget strategies (`stagger`, `lazy_dagger_query`) roll the learner out alone; the simulator state before
every frame's action is saved with the episode (`save_states`: `meta/dagger_states/episode_XXXXXX.npz` in the
dataset, written atomically; LeRobot's readers ignore it). After the round's rollouts, the strategy picks the states
to label (`select_top`, `select_uniform`), and each chosen state is restored (`load_states`, bit-exact) and labelled
as a human would label a replayed frame: the expert's action chunk from that state
(`rollout.label_from_state`), recorded as its own short episode linked to its source episode and frame.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from lerobot_dagger.envs.aloha.sim_state import SimState
from lerobot_dagger.errors import EpisodeNotFoundError
from lerobot_dagger.provenance import atomic_write_bytes

STATES_DIR = "meta/dagger_states"


def states_path(root: Path, episode_index: int) -> Path:
    return Path(root) / STATES_DIR / f"episode_{int(episode_index):06d}.npz"


def save_states(root: Path, episode_index: int, states: list[SimState]) -> Path:
    """Save an episode's per-frame simulator states (one `SimState` per frame) next to the dataset's metadata."""
    if not states:
        raise ValueError(f"episode {episode_index}: no states to save")
    buf = io.BytesIO()
    np.savez(buf, task=np.array(states[0].task), step=np.array([s.step for s in states]),
             qpos=np.stack([s.qpos for s in states]), qvel=np.stack([s.qvel for s in states]),
             physics=np.stack([s.physics for s in states]))
    path = states_path(root, episode_index)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_states(root: Path, episode_index: int) -> list[SimState]:
    """The saved states of an episode, in frame order (`EpisodeNotFoundError` when none were saved)."""
    path = states_path(root, episode_index)
    if not path.is_file():
        raise EpisodeNotFoundError(f"no saved simulator states for episode {episode_index} (missing {path})")
    with np.load(path) as z:
        task = str(z["task"])
        return [SimState(task, int(step), qpos, qvel, physics)
                for step, qpos, qvel, physics in zip(z["step"], z["qpos"], z["qvel"], z["physics"], strict=True)]


def query_count(n_states: int, fraction: float) -> int:
    """⌈fraction · n_states⌉ (at least 1 when there are states)."""
    return min(n_states, max(1, math.ceil(fraction * n_states))) if n_states else 0


def select_top(scores: list[np.ndarray], fraction: float) -> list[tuple[int, int]]:
    """(episode position, frame) of the ⌈fraction · N⌉ highest scores over all N frames of all episodes, in
    descending score order (ties: the earlier frame first). NaN scores are never chosen."""
    flat = np.concatenate([np.asarray(s, np.float64) for s in scores]) if scores else np.zeros(0)
    owner = np.concatenate([np.full(len(s), i) for i, s in enumerate(scores)]) if scores else np.zeros(0, int)
    frame = np.concatenate([np.arange(len(s)) for s in scores]) if scores else np.zeros(0, int)
    finite = np.flatnonzero(np.isfinite(flat))
    k = query_count(len(flat), fraction)
    order = finite[np.argsort(-flat[finite], kind="stable")][:k]
    return [(int(owner[i]), int(frame[i])) for i in order]


def select_uniform(lengths: list[int], count: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    """`count` distinct (episode position, frame) drawn uniformly over all frames of episodes of `lengths`."""
    total = int(sum(lengths))
    flat = rng.choice(total, size=min(count, total), replace=False)
    starts = np.cumsum([0, *lengths])
    owner = np.searchsorted(starts, flat, side="right") - 1
    return [(int(o), int(f - starts[o])) for o, f in zip(owner, flat, strict=True)]
