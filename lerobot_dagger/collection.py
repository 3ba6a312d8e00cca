"""Collection into a dataset: episodes of one round, rolled out under a strategy, become dataset rows.

`collect_round` creates or opens the dataset (`recorder.DaggerRecorder`), skips the seeds of this round that are
already recorded (so an interrupted round resumes), rolls out the rest (`rollout.iter_episodes`) and saves each as
an episode with its provenance (`provenance.EpisodeMeta`). Seeds: collection episode i of round r with base seed
`s` resets with `collection_seed(s, r, i) = s·100000 + r·1000 + i`.
"""

from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_dagger.adoption import adopt, dataset_scene, recording_features, uses_videos
from lerobot_dagger.checkpoints import check_policy_features, checkpoint_hash, resolve_checkpoint
from lerobot_dagger.config import CollectionSettings, CostSettings, SceneSettings
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.errors import ConfigError, Interrupted
from lerobot_dagger.gating.bundle import GateBundle, bundle_hash
from lerobot_dagger.gating.frames import read_frames
from lerobot_dagger.policy_runner import PolicyRunner
from lerobot_dagger.provenance import INFO, INFO_BACKUP, EpisodeMeta, lerobot_tasks, read_episode_table, read_info
from lerobot_dagger.recorder import DaggerRecorder
from lerobot_dagger.recovery import recover
from lerobot_dagger.rollout import LearnerAgreement, RolloutSpec, iter_episodes, label_from_state
from lerobot_dagger.schema import EXPERT_LABELED, GATE_SCORE
from lerobot_dagger.state_queries import load_states, recoverable, save_states
from lerobot_dagger.strategies import QueryConfig, StrategyConfig, make_strategy

logger = logging.getLogger(__name__)

MAX_EPISODES_PER_ROUND = 1000
#: Control frequency of the ALOHA scenes (Hz), the datasets' fps.
FPS = 50
ROBOT_TYPE = "aloha"


def collection_seed(base: int, round_index: int, episode: int) -> int:
    """Reset seed of collection episode `episode` of round `round_index` (disjoint across rounds and bases)."""
    if not 0 <= episode < MAX_EPISODES_PER_ROUND:
        raise ConfigError(f"episode index {episode} outside [0, {MAX_EPISODES_PER_ROUND})")
    return base * 100_000 + round_index * 1000 + episode


def round_counts(table, round_index: int) -> dict:
    """A round's totals from the episode table: episodes, frames, labels, expert steps, interventions, ..."""
    rows = table[table["dagger_round"] == round_index]
    return {
        "episodes": len(rows), "frames": int(rows["length"].sum()),
        "expert_labels": int(rows["n_expert_labels"].sum()), "expert_cost": float(rows["expert_cost"].sum()),
        "expert_time_steps": int(rows["expert_steps"].sum()),
        "interventions": int(rows["n_interventions"].sum()), "context_switches": int(rows["n_context_switches"].sum()),
        "collect_successes": int(rows["success"].fillna(False).astype(bool).sum()),
    }


def _exists(dataset_root: Path) -> bool:
    return (dataset_root / INFO).exists() or (dataset_root / INFO_BACKUP).exists()


def scene_for_dataset(dataset_root: Path, scene: SceneSettings) -> SceneSettings:
    """The scene that records into `dataset_root`: `scene` for a new dataset; for an existing one (the plugin's or
    any LeRobot dataset) `scene` with the dataset's observation settings (`adoption.dataset_scene`: obs type,
    cameras and their size, effort), logged where they differ. Raises `DatasetMismatchError` naming what the scenes
    cannot give (fps, robot type, state size, cameras), before anything is written."""
    dataset_root = Path(dataset_root)
    if not _exists(dataset_root):
        return scene
    derived = dataset_scene(read_info(dataset_root), scene, tasks=lerobot_tasks(dataset_root))
    changed = {f: getattr(derived, f) for f in ("obs_type", "cameras", "observation_height", "observation_width",
                                                  "effort") if getattr(derived, f) != getattr(scene, f)}
    if changed:
        logger.info("%s: the scene's observations follow the dataset: %s", dataset_root,
                    ", ".join(f"scene.{k}={v}" for k, v in changed.items()))
    return derived


def open_recorder(dataset_root: Path, scene: SceneSettings, collection: CollectionSettings, repo_id: str):
    """(recorder, episode table or None) for a new or an existing dataset.

    An existing dataset the plugin did not write gets its DAgger columns first (`adoption.adopt`, in place, its
    values unchanged); new episodes are recorded with its own feature specs (`adoption.recording_features`).
    """
    if _exists(dataset_root):
        with DatasetLock(dataset_root):
            recover(dataset_root)  # an interrupted write (or backfill) is finished or rolled back first
            report = adopt(dataset_root)
            if report is not None:
                logger.warning("%s: %s", dataset_root, report.summary())
            info = read_info(dataset_root)
            features = recording_features(info, scene, uses_videos(info))
            recorder = DaggerRecorder.open(dataset_root, features=features, fps=FPS,
                                           robot_type=info.get("robot_type"), task=scene.instruction)
        return recorder, read_episode_table(dataset_root)
    recorder = DaggerRecorder.create(dataset_root, repo_id=repo_id, fps=FPS, features=scene.features(
        collection.use_videos), robot_type=ROBOT_TYPE, task=scene.instruction, use_videos=collection.use_videos)
    return recorder, None


def _checkpoint_chunk_size(checkpoint: str) -> int:
    config = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())
    return int(config.get("chunk_size") or config.get("horizon") or 1)


def _label_queries(recorder, root: Path, *, scene, collection, strategy: QueryConfig, round_index: int, seeds,
                   checkpoint: str, cost: CostSettings, params: dict) -> None:
    """The query phase of a label-budget round: pick states from the round's rollouts and record each one's labels as
    an episode (`state_queries`). Queries already recorded (a resumed round) are not repeated."""
    table = read_episode_table(root)
    rows = table[table["dagger_round"] == round_index]
    extras = [json.loads(e or "{}") for e in rows["extra"]]
    done = {(q["episode_index"], q["frame_index"]) for e in extras if (q := e.get("query_of"))}
    rollouts = rows[[("query_of" not in e) for e in extras]]
    frames = read_frames(root, rollouts["episode_index"].tolist(), [GATE_SCORE])
    scores = [np.stack(g[GATE_SCORE].to_numpy()).reshape(-1) for _, g in frames.groupby("episode_index", sort=False)]
    order = frames["episode_index"].drop_duplicates().tolist()
    states = {int(e): load_states(root, int(e)) for e in order}
    eligible = [recoverable(states[int(e)]) for e in order]
    if (lost := sum(int((~e).sum()) for e in eligible)):
        logger.info("round %d: %d of %d visited states have an object out of reach and are not queried", round_index,
                    lost, sum(len(e) for e in eligible))
    steps = strategy.steps_per_query(_checkpoint_chunk_size(checkpoint))
    picks = strategy.select(scores, eligible, np.random.default_rng([round_index, *seeds]), steps)
    env, expert = scene.make_env(), collection.expert.make(scene.task)
    runner = PolicyRunner(checkpoint) if strategy.release_threshold is not None else None
    ckpt_hash = checkpoint_hash(checkpoint)
    for pos, frame in tqdm(picks, desc=f"round {round_index} queries ({strategy.type})", unit="query"):
        source = int(order[pos])
        if (source, frame) in done:
            continue
        release = runner and LearnerAgreement(runner, strategy.release_threshold, strategy.release_window)
        labels = label_from_state(env, expert, states[source][frame], steps, recorder.features, scene.episode_length,
                                  release=release, max_steps=strategy.max_query_steps)
        for f in labels:
            recorder.add_frame(f)
        recorder.save_episode(EpisodeMeta(
            round=round_index, strategy=strategy.type, strategy_params=params, checkpoint_path=checkpoint,
            checkpoint_hash=ckpt_hash, expert_cost=cost.cost(len(labels), state_queries=1),
            extra={"query_of": {"episode_index": source, "frame_index": frame}, "n_state_queries": 1},
        ))


@contextlib.contextmanager
def _saving(recorder: DaggerRecorder, round_index: int, root: Path):
    """The recorder's `with`; Ctrl-C inside becomes `Interrupted` saying how many episodes were saved."""
    before = recorder.committed_episodes
    try:
        with recorder:  # exits by writing every queued episode
            yield
    except KeyboardInterrupt:
        raise Interrupted(
            f"{recorder.committed_episodes - before} episodes of round {round_index} saved in {root} "
            f"({recorder.committed_episodes} in all); the episode in progress was discarded"
        ) from None


def collect_round(
    dataset_root: Path,
    *,
    scene: SceneSettings,
    collection: CollectionSettings,
    strategy: StrategyConfig,
    round_index: int,
    seeds: list[int],
    checkpoint: str | None,
    repo_id: str = "local/dagger",
    live=None,
    gate: str | None = None,
    cost: CostSettings | None = None,
) -> dict:
    """Roll out `seeds` under `strategy` and append them to the dataset as round `round_index`.

    Creates the dataset if needed; an existing one must have the same features / fps / robot type
    (`DatasetMismatchError` before anything is written). Seeds whose episode of this round is already recorded are
    skipped. Returns the round's counts (`round_counts`). `live` (a `rerun_logging.LiveView`) shows the frames as
    they are recorded (streamed step by step with one env process, per finished episode with more). `gate` is the
    round's gate folder for gated strategies; its content hash and the strategy's counters go to each episode's
    `extra` (`gate_path`, `gate_hash`, `gate_stats`). `cost` (default `CostSettings()`) prices each episode's
    expert labels (`expert_cost` in the episode table).
    """
    dataset_root = Path(dataset_root)
    scene.validate()
    collection.validate()
    strategy.validate()
    cost = cost or CostSettings()
    cost.validate()
    if checkpoint is not None:
        check_policy_features(checkpoint, scene.features(collection.use_videos),
                              where=f"task={scene.task}, obs_type={scene.obs_type}")
    recorder, table = open_recorder(dataset_root, scene, collection, repo_id)
    done = set() if table is None else set(table.loc[table["dagger_round"] == round_index, "seed"].dropna().astype(int))
    todo = [s for s in seeds if s not in done]
    spec = RolloutSpec(scene=scene.copy(), strategy=strategy, round_index=round_index, expert=collection.expert,
                       checkpoint=checkpoint, features=recorder.features,
                       post_success_steps=collection.post_success_steps, gate=None if gate is None else str(gate))
    ckpt_hash = checkpoint_hash(checkpoint) if checkpoint else None
    bundle = None if gate is None else GateBundle.load(gate, strategy.type)
    gate_extra = {} if gate is None else {"gate_path": str(gate), "gate_hash": bundle_hash(gate)}
    params = make_strategy(strategy, round_index, bundle).episode_params()
    live_meta = {"round": round_index, "strategy": strategy.type, "params": params, "task": scene.instruction}
    stream = live is not None and collection.num_envs == 1

    def on_frame(frame, step):
        if step == 0:
            live.start_episode(live_meta)
        live.log_frame(frame, step)

    episodes = iter_episodes(spec, todo, collection.num_envs, on_frame=on_frame if stream else None)
    with _saving(recorder, round_index, dataset_root):
        for result in tqdm(episodes, total=len(todo), desc=f"round {round_index} collect ({strategy.type})", unit="ep"):
            if live is not None and not stream:
                for step, frame in enumerate(result.frames):
                    on_frame(frame, step)
            if live is not None:
                live.end_episode(result.success)
            if not result.frames:  # diverged on its first step: nothing to keep
                logger.warning("seed %d: no frames recorded (simulation unstable at step 0)", result.seed)
                continue
            for frame in result.frames:
                recorder.add_frame(frame)
            episode_index = recorder.save_episode(EpisodeMeta(
                round=round_index, strategy=strategy.type, strategy_params=params, checkpoint_path=checkpoint,
                checkpoint_hash=ckpt_hash, seed=result.seed, success=result.success,
                expert_cost=cost.cost(sum(bool(f[EXPERT_LABELED][0]) for f in result.frames)),
                extra={**({"unstable": True} if result.unstable else {}),
                       **({"out_of_reach": True} if result.out_of_reach else {}), **gate_extra,
                       **({"gate_stats": result.strategy_stats} if result.strategy_stats else {})},
            ))
            if result.states:
                save_states(dataset_root, episode_index, result.states)
        if isinstance(strategy, QueryConfig):
            recorder.flush()
            _label_queries(recorder, dataset_root, scene=scene, collection=collection, strategy=strategy,
                           round_index=round_index, seeds=seeds, checkpoint=checkpoint, cost=cost, params=params)
    return round_counts(read_episode_table(dataset_root), round_index)
