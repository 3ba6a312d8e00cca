"""Label-budget strategies: states saved with a rollout and labelled afterwards, Stagger's one query per rollout,
lazy_dagger_query's top-α doubt selection, their cost, and bad parameters."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from fixtures import data_frames, tiny_run_config

from lerobot_dagger import schema
from lerobot_dagger.config import CollectionSettings, ExpertSettings, SceneSettings
from lerobot_dagger.envs.aloha.sim_state import SimState
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.gating.doubt import DoubtSettings
from lerobot_dagger.loop import run
from lerobot_dagger.policy_runner import PolicyRunner
from lerobot_dagger.provenance import read_episode_table
from lerobot_dagger.rollout import LearnerAgreement, label_from_state
from lerobot_dagger.state_queries import (
    load_states,
    query_count,
    recoverable,
    save_states,
    select_onsets,
    select_top,
    select_uniform,
)
from lerobot_dagger.strategies import LazyDAggerQueryConfig, StaggerConfig


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_labels_restored_from_saved_states_equal_the_online_labels(tmp_path, task):
    scene = SceneSettings(task=task, episode_length=60)
    env, expert = scene.make_env(), ExpertSettings().make(task)
    env.reset(seed=3)
    states, online = [], []
    for _ in range(60):
        state = env.unwrapped.get_state()
        states.append(state)
        online.append(expert.act(state))
        env.step(online[-1])
    save_states(tmp_path, 7, states)
    loaded = load_states(tmp_path, 7)
    fresh_env, fresh_expert = scene.make_env(), ExpertSettings().make(task)
    fresh_env.reset(seed=99)  # somewhere else entirely
    features = scene.features()
    for t in (0, 17, 59):
        frames = label_from_state(fresh_env, fresh_expert, loaded[t], 5, features, scene.episode_length)
        np.testing.assert_array_equal(frames[0][schema.EXPERT_ACTION], online[t].astype(np.float32))
        steps = min(5, 60 - t)
        assert len(frames) == steps  # the chunk stops at the episode's time limit
        # the whole chunk is the expert's own trajectory from that state: its later labels are the online ones too
        np.testing.assert_array_equal(np.stack([f[schema.EXPERT_ACTION] for f in frames]),
                                      np.stack(online[t:t + steps]).astype(np.float32))
        assert all(f[schema.SEGMENT][0] == schema.Segment.CORRECTION and f[schema.EXPERT_LABELED][0] for f in frames)


def test_selections():
    scores = [np.array([0.1, 0.9, np.nan]), np.array([0.5, 0.95, 0.2, 0.3])]
    assert select_top(scores, 0.3) == [(1, 1), (0, 1), (1, 0)]  # ⌈0.3 · 7⌉ = 3 highest, NaN never
    assert query_count(7, 1.0) == 7 and query_count(7, 0.01) == 1 and query_count(0, 0.5) == 0
    assert query_count(40, 0.3, span=5) == 3 and query_count(40, 0.01, span=5) == 1
    picks = select_uniform([np.ones(3, bool), np.ones(4, bool)], 5, np.random.default_rng(0))
    assert len(set(picks)) == 5 and all(f < (3, 4)[e] for e, f in picks)


def test_states_the_expert_cannot_recover_are_never_queried():
    scores = [np.array([0.1, 0.9, 0.8]), np.array([0.5, 0.95, 0.2, 0.3])]
    eligible = [np.array([True, False, True]), np.array([True, False, True, True])]
    rng = np.random.default_rng
    doubt = LazyDAggerQueryConfig(fraction=3 / 7)
    assert doubt.select(scores, eligible, rng(0), 1) == [(0, 2), (1, 0), (1, 3)]  # the two best are out of reach
    assert doubt.select(scores, [np.ones(3, bool), np.ones(4, bool)], rng(0), 1) == select_top(scores, 3 / 7)
    onset = LazyDAggerQueryConfig(fraction=3 / 7, selection="doubt_onset")
    assert onset.select(scores, eligible, rng(0), 1) == [(0, 2), (1, 0), (1, 3)]  # the same states, never out of reach
    for seed in range(10):
        for config in (LazyDAggerQueryConfig(fraction=5 / 7, selection="random"), StaggerConfig(queries=2)):
            picks = config.select(scores, eligible, rng(seed), 1)
            assert picks and all(eligible[e][f] for e, f in picks)
        # the draws of the old unmasked rule whenever none of them lands out of reach (records made then stay valid)
        before = _unmasked_uniform([3, 4], 2, rng(seed), 2)
        if all(eligible[e][f] for e, f in before):
            assert select_uniform(eligible, 2, rng(seed), 2) == before
        assert select_uniform([np.ones(3, bool), np.ones(4, bool)], 4, rng(seed), 2) == _unmasked_uniform(
            [3, 4], 4, rng(seed), 2)
    assert select_uniform([np.zeros(5, bool)], 2, rng(0)) == []


def _unmasked_uniform(lengths, count, rng, span):
    # select_uniform as it was before eligibility masks (commit 38a7cc3)
    owner = np.concatenate([np.full(n, i) for i, n in enumerate(lengths)])
    frame = np.concatenate([np.arange(n) for n in lengths])
    mask, picks = np.zeros(len(owner), bool), []
    while len(picks) < count and (free := np.flatnonzero(~mask)).size:
        for i in free[rng.choice(free.size, size=min(count - len(picks), free.size), replace=False)]:
            if not mask[i]:
                near = np.arange(max(0, i - span + 1), min(len(mask), i + span))
                mask[near[owner[near] == owner[i]]] = True
                picks.append((int(owner[i]), int(frame[i])))
    return picks


def _cube_state(env, x: float, vx: float = 0.0):
    """A transfer-cube state with the cube's centre at `x` (m), sliding along +x at `vx` (m/s)."""
    import mujoco

    u = env.unwrapped
    env.reset(seed=0)
    u.data.qpos[16:19] = [x, 0.5, 0.02]
    u.data.qvel[16] = vx
    mujoco.mj_forward(u.model, u.data)
    return u.get_state()


def test_a_query_segment_ends_before_a_state_the_expert_cannot_recover():
    scene = SceneSettings(task="transfer_cube", episode_length=60)
    env, expert, features = scene.make_env(), ExpertSettings().make("transfer_cube"), scene.features()
    away = _cube_state(env, 0.35)
    assert not recoverable([away])[0] and label_from_state(env, expert, away, 10, features, 60) == []
    sliding = _cube_state(env, 0.27, vx=3.0)  # still in reach, leaving it within a few control steps
    assert recoverable([sliding])[0]
    frames = label_from_state(env, expert, sliding, 10, features, 60)
    assert 1 <= len(frames) < 10
    env.unwrapped.set_state(sliding)  # replaying the labels: every labelled state in reach, the next one not
    for f in frames:
        assert recoverable([env.unwrapped.get_state()])[0]
        env.step(f[schema.EXPERT_ACTION].astype(np.float64))
    assert not recoverable([env.unwrapped.get_state()])[0]


def test_chunk_queries_never_overlap():
    # A doubtful stretch (frames 10-19 of episode 0) gets one 5-frame chunk; the next query is the best frame at
    # least 5 frames from it, in either direction; another episode's frames are not blocked by it.
    doubt = np.zeros(30)
    doubt[10:20] = np.linspace(1.0, 0.9, 10)
    doubt[3] = 0.5
    other = np.full(30, 0.05)
    other[12] = 0.95
    assert select_top([doubt, other], 1.0, span=2)[:5] == [(0, 10), (0, 12), (0, 14), (1, 12), (0, 16)]
    assert select_top([doubt, other], 0.25, span=5) == [(0, 10), (1, 12), (0, 15)]  # ⌈⌈0.25 · 60⌉ / 5⌉ = 3
    assert select_top([doubt, other], 0.4, span=5)[3:] == [(0, 3), (1, 0)]  # then the lone peak, then the rest
    for seed in range(20):
        lengths = [23, 7, 40]
        picks = select_uniform([np.ones(n, bool) for n in lengths], 9, np.random.default_rng(seed), span=5)
        assert len(picks) == 9 and all(f < lengths[e] for e, f in picks)
        for e in range(3):
            frames = sorted(f for p, f in picks if p == e)
            assert all(b - a >= 5 for a, b in zip(frames, frames[1:]))
    # more queries than the episodes can hold without overlap: as many as fit, none overlapping
    assert len(select_uniform([np.ones(10, bool)], 5, np.random.default_rng(0), span=5)) == 2


@pytest.mark.parametrize(("config", "field"), [
    (lambda: LazyDAggerQueryConfig(fraction=0.0), "strategy.fraction=0.0"),
    (lambda: LazyDAggerQueryConfig(fraction=1.5), "strategy.fraction=1.5"),
    (lambda: LazyDAggerQueryConfig(selection="max"), "strategy.selection='max'"),
    (lambda: LazyDAggerQueryConfig(doubt=DoubtSettings("ensemble")), "strategy.doubt.estimator='ensemble'"),
    (lambda: StaggerConfig(queries=0), "strategy.queries=0"),
    (lambda: StaggerConfig(label="trajectory"), "strategy.label='trajectory'"),
    (lambda: StaggerConfig(release_threshold=0.0), "strategy.release_threshold=0.0"),
    (lambda: StaggerConfig(label="frame", release_threshold=0.1), "strategy.release_threshold=0.1 needs label='chunk'"),
    (lambda: LazyDAggerQueryConfig(release_threshold=0.1, release_window=0), "strategy.release_window=0"),
    (lambda: LazyDAggerQueryConfig(release_threshold=0.1, max_query_steps=0), "strategy.max_query_steps=0"),
])
def test_bad_parameters_are_refused(config, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config().validate()


def _queries(out):
    table = read_episode_table(out / "dataset")
    round1 = table[table.dagger_round == 1]
    extras = [json.loads(e) for e in round1.extra]
    queries = round1[[("query_of" in e) for e in extras]]
    rollouts = round1[[("query_of" not in e) for e in extras]]
    return table, rollouts, queries, [e["query_of"] for e in extras if "query_of" in e]


def test_stagger_labels_one_chunk_per_rollout(tmp_path):
    out = tmp_path / "stagger"
    run(tiny_run_config(out, strategy=StaggerConfig(), eval_episodes=1))
    table, rollouts, queries, sources = _queries(out)
    assert len(rollouts) == 2 and (rollouts.n_expert_labels == 0).all() and (rollouts.expert_cost == 0).all()
    assert sorted(s["episode_index"] for s in sources) == sorted(rollouts.episode_index)  # one per rollout
    chunk = 5  # the tiny ACT's chunk_size
    lengths = [min(chunk, 20 - s["frame_index"]) for s in sources]
    assert queries.length.tolist() == lengths and (queries.n_expert_labels == queries.length).all()
    # one state query, the rest of the chunk at the trajectory factor (C = 0.2 by default)
    np.testing.assert_allclose(queries.expert_cost, [1.0 + 0.2 * (n - 1) for n in lengths])
    frames = data_frames(out / "dataset")
    rollout_frames = frames[frames.episode_index.isin(rollouts.episode_index)]
    assert not rollout_frames[schema.EXPERT_LABELED].any()
    assert np.isnan(np.stack(rollout_frames[schema.EXPERT_ACTION])).all()  # the expert was never asked online


def test_lazy_dagger_query_labels_the_top_fraction_by_doubt_without_overlap_and_resumes_without_repeats(tmp_path):
    out = tmp_path / "lazy_query"
    cfg = tiny_run_config(out, strategy=LazyDAggerQueryConfig(fraction=0.3, doubt=DoubtSettings(passes=3)),
                          eval_episodes=1)
    run(cfg)
    table, rollouts, queries, sources = _queries(out)
    frames = data_frames(out / "dataset")
    rollout_frames = frames[frames.episode_index.isin(rollouts.episode_index)]
    doubt = rollout_frames[schema.GATE_SCORE].to_numpy(np.float64).reshape(-1)
    n, chunk = len(doubt), 5  # the tiny ACT's chunk_size: a query labels 5 frames
    assert np.isfinite(doubt).all() and len(sources) == math.ceil(math.ceil(0.3 * n) / chunk)
    chosen = {(s["episode_index"], s["frame_index"]) for s in sources}
    # the highest-doubt frames, each passed over when within a chunk of a higher one chosen in its episode
    keys = list(zip(rollout_frames.episode_index, rollout_frames.frame_index, strict=True))
    expected = []
    for episode, frame in (keys[i] for i in np.argsort(-doubt, kind="stable")):
        if all(e != episode or abs(f - frame) >= chunk for e, f in expected):
            expected.append((episode, frame))
    assert chosen == set(expected[: len(sources)])
    assert queries.n_expert_labels.sum() <= math.ceil(0.3 * n) + chunk - 1  # about α · N labels, not α · N chunks
    # Collecting the same round again (a resumed round) repeats neither a rollout nor a query.
    from lerobot_dagger.collection import collect_round, collection_seed

    progress = json.loads((out / "progress.json").read_text())
    collect_round(out / "dataset", scene=cfg.scene, collection=CollectionSettings(), strategy=cfg.strategy,
                  round_index=1, seeds=[collection_seed(0, 1, i) for i in range(2)],
                  checkpoint=progress["checkpoints"]["0"])
    assert len(read_episode_table(out / "dataset")) == len(table)
    # The rollout with the most queries, its cube moved out of reach at every saved state (as if pushed off the
    # table): collecting the round again queries none of its states, and the next-best states of the others instead.
    worst = max(sorted({s["episode_index"] for s in sources}), key=[s["episode_index"] for s in sources].count)
    away = [SimState(st.task, st.step, np.r_[st.qpos[:16], 0.5, st.qpos[17:]], st.qvel, st.physics)
            for st in load_states(out / "dataset", worst)]
    save_states(out / "dataset", worst, away)
    collect_round(out / "dataset", scene=cfg.scene, collection=CollectionSettings(), strategy=cfg.strategy,
                  round_index=1, seeds=[collection_seed(0, 1, i) for i in range(2)],
                  checkpoint=progress["checkpoints"]["0"])
    _, _, _, after = _queries(out)
    added = {(s["episode_index"], s["frame_index"]) for s in after} - chosen
    others = [k for k in expected if k[0] != worst]
    assert added and added == set(others[: len(sources)]) - chosen


def test_a_released_query_goes_on_until_the_learner_agrees(tmp_path):
    """With `release_threshold` a chunk query runs past its chunk until the round's policy agrees with the expert
    for `release_window` steps: never at a threshold nothing meets (every query runs to `max_query_steps` or the
    time limit), at once for one everything meets (the chunk, then the first window)."""
    out = tmp_path / "released"
    strategy = LazyDAggerQueryConfig(fraction=0.3, doubt=DoubtSettings(passes=2), release_threshold=1e-9,
                                     release_window=2, max_query_steps=12)
    run(tiny_run_config(out, strategy=strategy, eval_episodes=1))
    _, _, queries, sources = _queries(out)
    assert len(queries) == 3  # ⌈⌈0.3 · 40⌉ / 5⌉ queries, as without the release
    assert queries.length.tolist() == [min(12, 20 - s["frame_index"]) for s in sources]
    np.testing.assert_allclose(queries.expert_cost, [1.0 + 0.2 * (n - 1) for n in queries.length])
    progress = json.loads((out / "progress.json").read_text())
    runner = PolicyRunner(progress["checkpoints"]["0"])
    scene = tiny_run_config(out).scene
    env, expert = scene.make_env(), ExpertSettings().make(scene.task)
    state = load_states(out / "dataset", int(queries.episode_index.min()) - 1)[0]  # a rollout's first state
    agree = LearnerAgreement(runner, threshold=1e9, window=2)
    frames = label_from_state(env, expert, state, 5, json.loads((out / "dataset/meta/info.json").read_text())[
        "features"], scene.episode_length, release=agree, max_steps=12)
    assert len(frames) == 5 and agree.agreeing == 5


def test_onset_queries_start_where_doubt_starts():
    # A stretch whose doubt rises to its peak at frame 19: the top-doubt query starts at the peak, the onset query at
    # frame 10, where the stretch begins, and the stretch's next uncovered frame (15) is the episode's second query.
    rising = np.zeros(40)
    rising[10:20] = np.linspace(0.5, 1.0, 10)
    lone = np.zeros(40)
    lone[30] = 0.8
    fraction = 11 / 80  # the 11 doubtful frames: the stretch and the lone peak; ⌈11 / 5⌉ = 3 queries
    assert select_top([rising, lone], fraction, span=5) == [(0, 19), (1, 30), (0, 14)]
    # every episode's first query (by score at it: the lone peak's 0.8 before the onset's 0.5), then the second
    assert select_onsets([rising, lone], fraction, span=5) == [(1, 30), (0, 10), (0, 15)]
    assert select_onsets([rising, lone], 2 / 80, span=5) == [(0, 18)]  # doubtful: frames 18, 19; one query, at 18
    assert select_onsets([rising, lone], 1.0, span=5)[:2] == [(0, 0), (1, 0)]  # all doubtful: every episode from 0
    assert select_onsets([np.full(4, np.nan)], 0.5) == [] and select_onsets([], 0.5) == []
    for seed in range(20):  # never overlapping, never NaN, the budget exactly where the frames allow
        rng = np.random.default_rng(seed)
        scores = [np.where(rng.random(n) < 0.2, np.nan, rng.random(n)) for n in (23, 7, 40)]
        picks = select_onsets(scores, 0.3, span=4)
        assert len(picks) <= query_count(70, 0.3, span=4) and all(np.isfinite(scores[e][f]) for e, f in picks)
        for e in range(3):
            frames = sorted(f for i, f in picks if i == e)
            assert all(b - a >= 4 for a, b in zip(frames, frames[1:], strict=False))
