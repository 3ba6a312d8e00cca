"""State queries: states a learner visited, saved with its rollout and labelled afterwards by the expert.

The label-budget strategies (`stagger`, `lazy_dagger_query`) roll the learner out alone; the simulator state before
every frame's action is saved with the episode (`save_states`: `meta/dagger_states/episode_XXXXXX.npz` in the
dataset, written atomically; LeRobot's readers ignore it). After the round's rollouts, the strategy picks the states
to label among the `recoverable` ones (`select_top`, `select_uniform`; no two queries' chunks overlap), and each
chosen state is restored (`load_states`, bit-exact) and labelled as a human would label a replayed frame: the
expert's action chunk from that state (`rollout.label_from_state`, ending before a state it cannot recover),
recorded as its own short episode linked to its source episode and frame; with a release rule
(`rollout.LearnerAgreement`) the expert goes on until the learner would agree with it again.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from lerobot_dagger.envs.aloha.sim_state import SimState
from lerobot_dagger.envs.aloha.tasks import objects_within_reach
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


def label_count(n_states: int, fraction: float) -> int:
    """The frames a round labels: ⌈fraction · n_states⌉, at least 1 when there are states, at most n_states."""
    return min(n_states, max(1, math.ceil(fraction * n_states))) if n_states else 0


def query_count(n_states: int, fraction: float, span: int = 1) -> int:
    """The queries of `span` labelled frames each that label ⌈fraction · n_states⌉ frames: ⌈⌈fraction · n_states⌉ /
    span⌉ (at least 1 when there are states)."""
    return -(-label_count(n_states, fraction) // span)


def _flat_frames(per_episode: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The frames of all episodes concatenated (episodes in order, then frames): the episode and frame of each."""
    if not per_episode:
        return np.zeros(0, int), np.zeros(0, int)
    return (np.concatenate([np.full(len(a), i) for i, a in enumerate(per_episode)]),
            np.concatenate([np.arange(len(a)) for a in per_episode]))


def _by_score(scores: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_flat_frames(scores)` and the flat indices of the finite scores in descending score order (ties: the earlier
    frame first)."""
    flat = np.concatenate([np.asarray(s, np.float64) for s in scores]) if scores else np.zeros(0)
    owner, frame = _flat_frames(scores)
    finite = np.flatnonzero(np.isfinite(flat))
    return owner, frame, finite[np.argsort(-flat[finite], kind="stable")]


def select_top(scores: list[np.ndarray], fraction: float, span: int = 1) -> list[tuple[int, int]]:
    """(episode position, frame) of the highest-scoring frames over all N frames of all episodes, in descending
    score order (ties: the earlier frame first), NaN scores never chosen: `query_count(N, fraction, span)` queries of
    `span` labelled frames each (1: a query is its frame), ⌈fraction · N⌉ labels in all. A query's frames
    `[f, f + span)` overlap no other's: a frame within `span` of a chosen one in its episode is passed over, so
    doubtful stretches get one chunk, not a chunk per frame."""
    owner, frame, ranked = _by_score(scores)
    count = query_count(len(owner), fraction, span)
    blocked = _Blocked(owner, span)
    picks = []
    for i in ranked:
        if len(picks) == count:
            break
        if not blocked.taken(i):
            blocked.take(i)
            picks.append((int(owner[i]), int(frame[i])))
    return picks


def select_onsets(scores: list[np.ndarray], fraction: float, span: int = 1) -> list[tuple[int, int]]:
    """(episode position, frame) of `query_count(N, fraction, span)` queries that start where doubt starts.

    The doubtful frames are `select_top`'s ⌈fraction · N⌉ highest-scoring ones (NaN never); each episode's are
    covered in time order by queries of `span` frames, each starting at the first doubtful frame its episode's
    earlier queries leave uncovered: the first query of a doubtful stretch is at its onset, not at its peak.
    Queries are taken by their rank in their episode (every episode's first, then every second, ...), within a rank
    by descending score at the query's frame (ties: the earlier episode), until the count is reached. Queries of one
    episode are at least `span` apart, so their chunks never overlap."""
    owner, frame, ranked = _by_score(scores)
    doubtful = np.sort(ranked[:label_count(len(owner), fraction)])  # flat order: by episode, then by frame
    candidates, covered, rank = [], {}, {}
    for e, f in zip(owner[doubtful].tolist(), frame[doubtful].tolist(), strict=True):
        if f >= covered.get(e, 0):
            candidates.append((rank.get(e, 0), -float(scores[e][f]), e, f))
            rank[e], covered[e] = rank.get(e, 0) + 1, f + span
    candidates.sort()
    return [(e, f) for _, _, e, f in candidates[:query_count(len(owner), fraction, span)]]


def select_uniform(eligible: list[np.ndarray], count: int, rng: np.random.Generator,
                   span: int = 1) -> list[tuple[int, int]]:
    """`count` (episode position, frame) drawn uniformly over the frames where `eligible` (one (T_i,) bool array per
    episode) is True, no two of one episode within `span` frames (`select_top`'s rule; fewer when the eligible frames
    cannot hold `count`). Frames are drawn from all those still free; a draw that is not eligible, or falls inside a
    chosen query's span, is drawn again from the frames still free (so the draws are those of an all-eligible round
    whenever none lands on an ineligible frame)."""
    owner, frame = _flat_frames(eligible)
    ok = np.concatenate([np.asarray(e, bool) for e in eligible]) if eligible else np.zeros(0, bool)
    blocked = _Blocked(owner, span)
    picks: list[tuple[int, int]] = []
    while len(picks) < count and (free := blocked.free()).size:
        for i in free[rng.choice(free.size, size=min(count - len(picks), free.size), replace=False)]:
            if blocked.taken(i):
                continue
            if ok[i]:
                blocked.take(i)
                picks.append((int(owner[i]), int(frame[i])))
            else:
                blocked.exclude(i)
    return picks


def recoverable(states: list[SimState]) -> np.ndarray:
    """(T,) bool: which of an episode's saved states the expert can label, those with every object within the
    arms' reach (`envs.aloha.tasks.objects_within_reach`); a query at any other state would record the expert's
    futile motion as labels."""
    return np.array([objects_within_reach(s.environment_state) for s in states], bool)


class _Blocked:
    """Flat frame indices (episodes concatenated) that a new query may not start at: within `span` of a chosen one in
    its episode, so chosen chunks `[f, f + span)` never overlap."""

    def __init__(self, owner: np.ndarray, span: int):
        self.owner, self.span = owner, span
        self.mask = np.zeros(len(owner), bool)

    def taken(self, i: int) -> bool:
        return bool(self.mask[i])

    def take(self, i: int) -> None:
        lo, hi = max(0, i - self.span + 1), min(len(self.mask), i + self.span)
        near = np.arange(lo, hi)
        self.mask[near[self.owner[near] == self.owner[i]]] = True

    def exclude(self, i: int) -> None:
        """Frame `i` alone is never chosen (an ineligible draw), its neighbours stay free."""
        self.mask[i] = True

    def free(self) -> np.ndarray:
        return np.flatnonzero(~self.mask)

