"""Datasets the plugin did not write: the scene that records into them, and their DAgger columns backfilled.

A LeRobot dataset recorded by stock tools (`LeRobotDataset.create`, `lerobot-record`, the hub's aloha sets with
`observation.images.top` 480×640 + `observation.state` + `action`) has observations and `action` but none of the
per-frame DAgger columns (`schema`). Before the plugin appends a round to it:

* `dataset_scene(info, scene)` derives the scene's observation settings (obs type, cameras and their size, effort)
  from the dataset's features, and refuses, naming the value and what the scenes give, a dataset they cannot
  extend: fps other than 50, a robot type other than aloha, a state or action size other than 14, a camera the
  scenes do not have, an `observation.*` key they do not produce, an object-pose size of another task.
* `adopt(root)` adds the DAgger columns to the existing episodes **in place**: every original column and file is
  kept byte for byte in value (data files are rewritten with the new columns appended; videos are not touched),
  the user's own features are kept. The frames are marked as imported: `control_source=dataset` (who acted is not
  known), `expert_labeled=False` and `expert_action` NaN (no label of the plugin's expert is claimed, so they count
  no expert labels or cost; the training view still trains on their `action`, the demonstrator's), no
  interventions, or, for a dataset with
  LeRobot's `intervention` column (`lerobot-rollout --strategy.type=dagger`), intervention frames as human
  corrections and the others as policy steps. The episode table names them `source="dataset:<repo_id>/<ep>"`,
  `strategy="imported"`, round 0.

Crash safety: the rewritten files are first written beside the originals (`<file>.adopt`), fsync'ed, and listed in
the journal `meta/dagger_adopt.json`, whose atomic creation is the commit point; then each is renamed over its
original. `finish_adoption` (run by every writer through `recovery.recover`) completes a committed adoption that a
crash interrupted and deletes the staged files of an uncommitted one, whose originals were never touched.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import envs, schema
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.errors import DatasetMismatchError
from lerobot_dagger.provenance import (
    INFO,
    atomic_write_bytes,
    atomic_write_parquet,
    derive_episode_table,
    fsync_paths,
    read_info,
    repo_id_of,
    table_rows,
    write_info_backup,
    write_sidecar,
)
from lerobot_dagger.validation import LEROBOT_DEFAULT_KEYS, feature_mismatches

logger = logging.getLogger(__name__)

#: How the DAgger columns are filled for a dataset that lacks them (see the module docstring).
BACKFILL_MODES = ("dataset", "rollout")
#: The control frequency of the scenes (Hz); a dataset at another rate cannot take their episodes.
SCENE_FPS = 50
#: Robot types of datasets the scenes can extend (stock datasets often leave it unset).
ROBOT_TYPES = (None, "aloha")
#: Per-frame features that LeRobot's sim datasets carry besides observations, filled by the recorder per episode.
EPISODE_FILLED = (schema.NEXT_DONE,)
JOURNAL = "meta/dagger_adopt.json"
STAGED_SUFFIX = ".adopt"


# ---------------------------------------------------------------------------------------------------------------
# Which scene records into a dataset
# ---------------------------------------------------------------------------------------------------------------


def dataset_scene(info: dict, scene, tasks: list[str] = ()):
    """`scene` (a `config.SceneSettings`) with its observation settings taken from the dataset's `info`.

    task: the scene task whose instruction is one of the dataset's `tasks` strings, else `scene.task`; obs type:
    "state" when the dataset has `observation.environment_state` (its size must be the task's), else
    "pixels_agent_pos" with the dataset's cameras and their (one) height and width; `effort` from
    `observation.effort`. Raises `DatasetMismatchError` naming every value the scenes cannot give.
    """
    feats = {k: v for k, v in info["features"].items() if k not in LEROBOT_DEFAULT_KEYS}
    named = sorted({t for t in envs.TASKS if envs.get_task(t).instruction in set(tasks)})
    if len(named) == 1 and named[0] != scene.task:
        logger.info("the dataset's task string is the instruction of scene task %r; recording %r", named[0], named[0])
        scene = dataclasses.replace(scene, task=named[0])
    problems = [] if len(named) < 2 else [f"episodes of several scene tasks {named}"]
    if int(info.get("fps", 0)) != SCENE_FPS:
        problems.append(f"fps {info.get('fps')!r} (the ALOHA scenes run at {SCENE_FPS} Hz)")
    if info.get("robot_type") not in ROBOT_TYPES:
        problems.append(f"robot_type {info.get('robot_type')!r} (the scenes are ALOHA bimanual: 'aloha' or unset)")
    for key in (schema.OBS_STATE, schema.ACTION):
        spec = feats.get(key)
        if spec is None:
            problems.append(f"no {key!r} feature (the scenes record a ({schema.ACTION_DIM},) {key})")
        elif tuple(spec["shape"]) != (schema.ACTION_DIM,):
            problems.append(f"{key} of size {tuple(spec['shape'])} (the scenes' joints are ({schema.ACTION_DIM},): "
                            "two 6-joint arms and their grippers)")
    cams = {k.removeprefix(f"{schema.OBS_IMAGES}."): tuple(v["shape"]) for k, v in feats.items()
            if k.startswith(f"{schema.OBS_IMAGES}.")}
    unknown = sorted(c for c in cams if c not in envs.CAMERAS)
    if unknown:
        problems.append(f"camera(s) {unknown} (the scenes have {list(envs.CAMERAS)})")
    sizes = set(cams.values())
    if len(sizes) > 1:
        problems.append(f"cameras of different sizes {sorted(sizes)} (the scenes render every camera at one size)")
    if any(len(s) != 3 or s[2] != 3 for s in sizes):
        problems.append(f"camera shapes {sorted(sizes)} (the scenes give (height, width, 3) RGB images)")
    known = {schema.OBS_STATE, schema.OBS_VELOCITY, schema.OBS_EFFORT, schema.OBS_ENV_STATE}
    other_obs = sorted(k for k in feats if k.startswith("observation.") and k not in known
                       and not k.startswith(f"{schema.OBS_IMAGES}."))
    if other_obs:
        problems.append(f"observation feature(s) {other_obs} that the scenes do not produce")
    if schema.OBS_VELOCITY in feats:
        problems.append(f"{schema.OBS_VELOCITY!r} (the scenes' recorders do not record joint velocities)")
    env_state = feats.get(schema.OBS_ENV_STATE)
    task_dim = envs.get_task(scene.task).env_state_dim
    if env_state is not None and tuple(env_state["shape"]) != (task_dim,):
        other = [t for t in envs.TASKS if envs.get_task(t).env_state_dim == tuple(env_state["shape"])[0]]
        problems.append(f"{schema.OBS_ENV_STATE} of size {tuple(env_state['shape'])} (task {scene.task!r} has "
                        f"({task_dim},)" + (f"; --scene.task={other[0]} has that size)" if other else ")"))
    if env_state is not None and cams:
        problems.append("both object poses and cameras (a scene records one of the two observation types)")
    if env_state is None and not cams:
        problems.append(f"neither {schema.OBS_ENV_STATE} nor cameras (a policy here needs one of them)")
    if problems:
        raise DatasetMismatchError("the scenes cannot record into this dataset: " + "; ".join(problems))
    derived = {"effort": schema.OBS_EFFORT in feats}
    if env_state is not None:
        derived["obs_type"] = "state"
    else:
        (h, w, _), = sizes
        derived |= {"obs_type": "pixels_agent_pos", "cameras": sorted(cams, key=list(envs.CAMERAS).index),
                    "observation_height": int(h), "observation_width": int(w)}
    return dataclasses.replace(scene, **derived)


def uses_videos(info: dict) -> bool:
    """Whether the dataset stores its cameras as videos (else as images in the parquet files, or it has none)."""
    return not any(v["dtype"] == "image" for v in info["features"].values())


def recording_features(info: dict, scene, use_videos: bool) -> dict[str, dict]:
    """The features a recorder appends with into a dataset: the scene's, with the dataset's own specs (names,
    video info) where it has them, and the per-episode features it carries (`EPISODE_FILLED`). Raises
    `DatasetMismatchError` when they differ in dtype / shape, or the dataset has a feature nobody can fill."""
    ours = scene.features(use_videos)
    theirs = {k: v for k, v in info["features"].items() if k not in LEROBOT_DEFAULT_KEYS}
    extra = sorted(k for k in theirs if k not in ours and k not in EPISODE_FILLED)
    diffs = feature_mismatches({k: v for k, v in ours.items() if k in theirs},
                               {k: v for k, v in theirs.items() if k in ours}, names=False)
    missing = sorted(k for k in ours if k not in theirs)
    if extra:
        diffs.append(f"the dataset's feature(s) {extra} have no value for new episodes "
                     f"(the recorder fills {list(EPISODE_FILLED)} itself)")
    if missing:
        diffs.append(f"the scene records {missing}, which the dataset lacks")
    if diffs:
        raise DatasetMismatchError("cannot append to the dataset: " + "; ".join(diffs))
    return {k: theirs[k] for k in theirs}


# ---------------------------------------------------------------------------------------------------------------
# Backfilling the DAgger columns
# ---------------------------------------------------------------------------------------------------------------


def backfill_mode(info: dict) -> str | None:
    """How `info`'s dataset is backfilled: None (it has the DAgger columns), "rollout" (LeRobot's `intervention`
    only) or "dataset"."""
    feats = info["features"]
    if all(k in feats for k in schema.DAGGER_KEYS):
        return None
    return "rollout" if schema.INTERVENTION in feats else "dataset"


def backfill_columns(df: pd.DataFrame, mode: str, dagger_round: int) -> dict[str, np.ndarray]:
    """The DAgger columns of a dataset's frames (`df`: `action`, and `intervention` in mode "rollout"), filled as
    the module docstring says. Returns (N,) / (N, 14) arrays keyed by `schema.DAGGER_KEYS`."""
    n = len(df)
    action = np.stack(df[schema.ACTION].to_numpy()).astype(np.float32)
    nan = np.full_like(action, np.nan)
    if mode == "dataset":
        iv = np.zeros(n, bool)
        cs = np.full(n, int(schema.ControlSource.DATASET), np.int64)
        el = np.zeros(n, bool)  # no label claimed; the training view still trains on `control_source=dataset` frames
        pol, exp, seg = nan, nan, np.full(n, int(schema.Segment.NONE), np.int64)
    elif mode == "rollout":
        iv = df[schema.INTERVENTION].to_numpy(bool).reshape(-1)
        cs = np.where(iv, int(schema.ControlSource.HUMAN), int(schema.ControlSource.POLICY)).astype(np.int64)
        el = iv.copy()
        pol = np.where(iv[:, None], np.nan, action).astype(np.float32)
        exp = np.where(iv[:, None], action, np.nan).astype(np.float32)
        seg = np.where(iv, int(schema.Segment.CORRECTION), int(schema.Segment.NONE)).astype(np.int64)
    else:
        raise ValueError(f"backfill mode {mode!r}; expected one of {BACKFILL_MODES}")
    return {
        schema.INTERVENTION: iv, schema.CONTROL_SOURCE: cs, schema.EXPERT_LABELED: el,
        schema.POLICY_ACTION: pol, schema.EXPERT_ACTION: exp, schema.EXECUTED_ACTION: action,
        schema.GATE_SCORE: np.full(n, np.nan, np.float32), schema.SEGMENT: seg,
        schema.DAGGER_ROUND: np.full(n, int(dagger_round), np.int64),
    }


def _add_features(where: Path, feats: dict, mode: str | None, target_features: dict | None) -> list[str]:
    """Add the missing DAgger features to `feats` (in place; vectors named like `action`) and the
    `EPISODE_FILLED` ones of `target_features`, take the names of `target_features`; returns the added keys. Raises
    before anything is written if dtypes / shapes disagree."""
    dagger = schema.dagger_features()
    new_keys = [k for k in schema.DAGGER_KEYS if k not in feats]
    if new_keys and mode is None:
        raise ValueError(f"{where} lacks the DAgger features {new_keys}; give a backfill mode ({BACKFILL_MODES})")
    for k in new_keys:
        same_as_action = dagger[k]["shape"] == dagger[schema.ACTION]["shape"]
        feats[k] = {**dagger[k], "names": feats[schema.ACTION]["names"]} if same_as_action else dict(dagger[k])
    for k in EPISODE_FILLED:
        if target_features and k in target_features and k not in feats:
            feats[k] = dict(target_features[k])
            new_keys.append(k)
    if target_features:
        shared = {k: v for k, v in target_features.items() if k in feats}
        diffs = feature_mismatches(shared, {k: feats[k] for k in shared}, names=False)
        if diffs:
            raise DatasetMismatchError(f"{where}: " + "; ".join(diffs))
        for k, spec in shared.items():
            if k not in LEROBOT_DEFAULT_KEYS:
                feats[k]["names"] = spec.get("names")
    return new_keys


def backfill(root: Path, *, mode: str | None, dagger_round: int | None, target_features: dict | None,
             write: Callable[[Path, object], None]) -> tuple[dict, dict, list[str]]:
    """Compute the backfilled files of the dataset at `root` and hand each to `write(path, arrow_table)`.

    Adds the missing DAgger columns (per `mode`) and the `EPISODE_FILLED` columns `target_features` has (e.g.
    `next.done`, True on each episode's last frame) to every data file, and their per-episode stats to every
    `meta/episodes` file; sets `dagger_round` of every frame when `dagger_round` is given; takes the feature names
    of `target_features` (names are metadata only; LeRobot's merge compares them). Original columns are carried
    over unchanged. Returns (new info.json dict, new stats dict, added keys); nothing at `root` is modified here.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import load_stats

    info = json.loads((root / INFO).read_text())
    feats = info["features"]
    new_keys = _add_features(root, feats, mode, target_features)
    # LeRobot's loader turns JSON shape lists into tuples, and `(1,)` selects a scalar column.
    hf_features = get_hf_features_from_features({k: {**v, "shape": tuple(v["shape"])} for k, v in feats.items()})
    recompute = set(new_keys) | ({schema.DAGGER_ROUND} if dagger_round is not None else set())
    rec_feats = {k: feats[k] for k in recompute}
    ep_stats: dict[int, dict] = {}
    for p in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(p)
        keep = [c for c in (schema.ACTION, schema.INTERVENTION, "episode_index", "frame_index")
                if c in table.column_names]
        df = table.select(keep).to_pandas()
        cols = backfill_columns(df, mode, dagger_round or 0) if set(new_keys) & set(schema.DAGGER_KEYS) else {}
        if schema.NEXT_DONE in new_keys:  # an episode's frames never span two data files
            last = df.groupby("episode_index")["frame_index"].transform("max").to_numpy()
            cols[schema.NEXT_DONE] = df["frame_index"].to_numpy() == last
        if dagger_round is not None:
            cols[schema.DAGGER_ROUND] = np.full(len(df), int(dagger_round), np.int64)
        cols = {k: v for k, v in cols.items() if k in recompute}
        for k, v in cols.items():
            if v.ndim > 1:  # LeRobot stores vectors as fixed_size_list
                arr = pa.FixedSizeListArray.from_arrays(pa.array(v.astype(np.float32).ravel()), v.shape[1])
            else:
                arr = pa.array(v)
            if k in table.column_names:
                table = table.set_column(table.schema.get_field_index(k), k, arr)
            else:
                table = table.append_column(k, arr)
        eps = df["episode_index"].to_numpy()
        for ep in np.unique(eps):
            m = eps == ep
            ep_stats[int(ep)] = compute_episode_stats({k: cols[k][m] for k in recompute}, rec_feats)
        table = table.select([k for k in hf_features if k in table.column_names])
        write(p, table.cast(hf_features.arrow_schema))
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        table = pq.read_table(p)
        episodes = table["episode_index"].to_pylist()
        for k in recompute:
            for stat in next(iter(ep_stats.values()))[k]:
                # typed as LeRobot writes them; an all-NaN column (expert_action of imported frames) stays NaN
                values = pa.array([np.asarray(ep_stats[int(e)][k][stat]).tolist() for e in episodes],
                                  type=pa.list_(pa.int64() if stat == "count" else pa.float64()))
                name = f"stats/{k}/{stat}"
                if name in table.column_names:
                    table = table.set_column(table.schema.get_field_index(name), name, values)
                else:
                    table = table.append_column(name, values)
        write(p, table)
    stats = load_stats(root) or {}
    stats.update(aggregate_stats([{k: s[k] for k in recompute} for s in ep_stats.values()]) if ep_stats else {})
    return info, stats, new_keys


# ---------------------------------------------------------------------------------------------------------------
# In place, crash-safe
# ---------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AdoptionReport:
    """What `adopt` did: the columns it added, how it filled them, and the episodes / frames it marked."""

    added: list[str]
    mode: str
    episodes: int
    frames: int

    def summary(self) -> str:
        return (f"backfilled {self.episodes} existing episodes ({self.frames} frames) as imported "
                f"(mode {self.mode!r}): added {', '.join(self.added)}; original values unchanged")


def adopt(root: str | Path) -> AdoptionReport | None:
    """Add the DAgger columns to the existing episodes of the dataset at `root` in place (see the module
    docstring); None when it already has them. Takes the dataset's writer lock (re-entrant)."""
    from lerobot.datasets.utils import serialize_dict

    root = Path(root)
    with DatasetLock(root, command=f"adopt {root}"):
        finish_adoption(root)
        info = read_info(root)
        mode = backfill_mode(info)
        if mode is None:
            return None
        staged: list[Path] = []

        def stage(path: Path, table) -> None:
            target = path.with_name(path.name + STAGED_SUFFIX)
            atomic_write_parquet(target, table)
            staged.append(target)

        try:
            # dagger_round=None: a dataset's own round column is kept; a new one is 0.
            new_info, stats, added = backfill(root, mode=mode, dagger_round=None, target_features=None, write=stage)
            stats_tmp = root / "meta" / f"stats.json{STAGED_SUFFIX}"
            atomic_write_bytes(stats_tmp, json.dumps(serialize_dict(stats), indent=4).encode())  # as write_stats
            info_tmp = root / f"{INFO}{STAGED_SUFFIX}"
            atomic_write_bytes(info_tmp, json.dumps(new_info, indent=4).encode())
            staged += [stats_tmp, info_tmp]
            fsync_paths([*staged, *{p.parent for p in staged}])
            journal = {"staged": [str(p.relative_to(root)) for p in staged], "mode": mode, "added": added}
            atomic_write_bytes(root / JOURNAL, json.dumps(journal, indent=2).encode(), durable=True)  # commit point
        except BaseException:
            for p in staged:
                p.unlink(missing_ok=True)
            raise
        _roll_forward(root, journal)
        table = derive_episode_table(root)
        report = AdoptionReport(added, mode, len(table), int(table["length"].sum()) if len(table) else 0)
        logger.info("%s: %s", root, report.summary())
        return report


def finish_adoption(root: str | Path) -> list[str]:
    """Complete an adoption a crash interrupted after its commit, or delete the staged files of one interrupted
    before it (the originals are untouched then). Returns the files acted on (relative to `root`)."""
    root = Path(root)
    journal_path = root / JOURNAL
    if journal_path.exists():
        journal = json.loads(journal_path.read_text())
        done = [s for s in journal["staged"] if (root / s).exists()]
        _roll_forward(root, journal)
        return done
    leftovers = [*root.glob(f"meta/**/*{STAGED_SUFFIX}"), *root.glob(f"data/**/*{STAGED_SUFFIX}")]
    for p in leftovers:
        p.unlink()
    return [str(p.relative_to(root)) for p in leftovers]


def _roll_forward(root: Path, journal: dict) -> None:
    """Rename every staged file over its original (idempotent), write the episode table, drop the journal."""
    for rel in journal["staged"]:
        staged = root / rel
        if staged.exists():
            os.replace(staged, root / rel.removesuffix(STAGED_SUFFIX))
    repo_id = repo_id_of(root)
    write_info_backup(root, repo_id)
    table = derive_episode_table(root)
    table = table.assign(source=[f"dataset:{repo_id}/{int(e)}" for e in table["episode_index"]], strategy="imported")
    write_sidecar(root, table_rows(table), durable=True)
    (root / JOURNAL).unlink(missing_ok=True)
