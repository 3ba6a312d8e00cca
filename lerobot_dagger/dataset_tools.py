"""Dataset surgery on lerobot-dagger datasets, named like LeRobot's `dataset_tools`: merge (aggregate), delete
episodes, backfill DAgger columns into plain datasets, import `lerobot-rollout` DAgger datasets, and a stock
`LeRobotDataset` over chosen rounds.

Every operation writes a new dataset and never modifies its sources; the result has a sidecar episode table
consistent with `meta/episodes` (`provenance`), so `read_episode_table` keeps strategy, seed, success and counts.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import schema
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.errors import DatasetMismatchError
from lerobot_dagger.lerobot_compat.dataset_fixes import fix_meta_episode_pointers, restore_nans
from lerobot_dagger.provenance import (
    atomic_write_bytes,
    atomic_write_parquet,
    derive_episode_table,
    episodes_for_rounds,
    episodes_up_to_round,
    read_episode_table,
    repo_id_of,
    table_rows,
    write_info_backup,
    write_sidecar,
)
from lerobot_dagger.validation import LEROBOT_DEFAULT_KEYS, feature_mismatches

#: How the DAgger columns are filled for datasets that lack them.
BACKFILL_MODES = ("demo", "rollout")


def training_dataset(root: str | Path, *, rounds=None, up_to: int | None = None, repo_id: str | None = None, **kwargs):
    """A stock `LeRobotDataset` over the episodes of a round set (`rounds`) or of rounds ≤ `up_to`.

    `kwargs` go to `LeRobotDataset` (delta_timestamps, video_backend, ...). For `lerobot-train`, pass the same
    selection as `--dataset.episodes="[...]"` (see `provenance.episodes_for_rounds`).
    """
    from lerobot.datasets import LeRobotDataset

    if (rounds is None) == (up_to is None):
        raise ValueError("give exactly one of rounds=[...] or up_to=n")
    eps = episodes_for_rounds(root, rounds) if rounds is not None else episodes_up_to_round(root, up_to)
    if not eps:
        raise ValueError(f"{root}: no episodes in rounds {rounds if rounds is not None else f'<= {up_to}'}")
    kwargs.setdefault("video_backend", "pyav")
    return LeRobotDataset(repo_id or repo_id_of(Path(root)), root=root, episodes=eps, **kwargs)


# ---------------------------------------------------------------------------------------------------------------
# Backfill
# ---------------------------------------------------------------------------------------------------------------


def _backfill_columns(df: pd.DataFrame, mode: str, dagger_round: int) -> dict[str, np.ndarray]:
    """DAgger columns for frames of a plain demo (`mode="demo"`: the expert acted and labelled every frame) or of a
    `lerobot-rollout --strategy.type=dagger` dataset (`mode="rollout"`: `intervention` True = human correction,
    whose `action` is the teleop label; else the policy acted, no label)."""
    n = len(df)
    action = np.stack(df[schema.ACTION].to_numpy()).astype(np.float32)
    nan = np.full_like(action, np.nan)
    if mode == "demo":
        iv = np.zeros(n, bool)
        cs = np.full(n, int(schema.ControlSource.EXPERT), np.int64)
        el = np.ones(n, bool)
        pol, exp, seg = nan, action, np.full(n, int(schema.Segment.NONE), np.int64)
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


def _copy_tree(src: Path, dst: Path) -> None:
    """Copy a dataset; videos are hard-linked where possible (they are only ever replaced, never edited)."""

    def link_or_copy(s, d):
        if "/videos/" in s:
            try:
                os.link(s, d)
                return d
            except OSError:
                pass
        return shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link_or_copy,
                    ignore=shutil.ignore_patterns("images", "tmp*", ".*.tmp-*", ".cache"))



def _backfill_features(src: Path, feats: dict, mode: str | None, target_features: dict | None) -> list[str]:
    """Add the missing DAgger features to `feats` (in place) and take the names of `target_features`;
    returns the added keys. Raises before anything is written if dtypes / shapes disagree."""
    dagger = schema.dagger_features()
    new_keys = [k for k in schema.DAGGER_KEYS if k not in feats]
    if new_keys and mode is None:
        raise ValueError(f"{src} lacks the DAgger features {new_keys}; give a backfill mode ({BACKFILL_MODES})")
    for k in new_keys:
        same_as_action = dagger[k]["shape"] == dagger[schema.ACTION]["shape"]
        feats[k] = {**dagger[k], "names": feats[schema.ACTION]["names"]} if same_as_action else dict(dagger[k])
    if target_features:
        shared = {k: v for k, v in target_features.items() if k in feats}
        diffs = feature_mismatches(shared, {k: feats[k] for k in shared}, names=False)
        if diffs:
            raise DatasetMismatchError(f"{src}: " + "; ".join(diffs))
        for k, spec in shared.items():
            if k not in LEROBOT_DEFAULT_KEYS:
                feats[k]["names"] = spec.get("names")
    return new_keys


def _backfill_dataset(src: Path, dst: Path, *, mode: str | None, dagger_round: int | None,
                      target_features: dict[str, dict] | None) -> None:
    """Copy `src` to `dst`, adding missing DAgger columns (per `mode`), setting `dagger_round` (if given) and the
    feature `names` of `target_features` (names are metadata only; LeRobot's merge compares them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import load_stats, write_stats

    _copy_tree(src, dst)
    info = json.loads((dst / "meta/info.json").read_text())
    feats = info["features"]
    new_keys = _backfill_features(src, feats, mode, target_features)
    # LeRobot's loader turns JSON shape lists into tuples, and `(1,)` selects a scalar column.
    hf_features = get_hf_features_from_features({k: {**v, "shape": tuple(v["shape"])} for k, v in feats.items()})
    recompute = set(new_keys) | ({schema.DAGGER_ROUND} if dagger_round is not None else set())
    rec_feats = {k: feats[k] for k in recompute}
    ep_stats: dict[int, dict] = {}
    for p in sorted((dst / "data").rglob("*.parquet")):
        table = pq.read_table(p)
        keep = [c for c in (schema.ACTION, schema.INTERVENTION, "episode_index") if c in table.column_names]
        df = table.select(keep).to_pandas()
        cols = _backfill_columns(df, mode, dagger_round or 0) if new_keys else {}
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
        atomic_write_parquet(p, table.cast(hf_features.arrow_schema))
    # Per-episode stats columns of the new features, then the dataset stats.
    for p in sorted((dst / "meta/episodes").rglob("*.parquet")):
        df = pd.read_parquet(p)
        for k in recompute:
            for stat in next(iter(ep_stats.values()))[k]:
                df[f"stats/{k}/{stat}"] = [np.asarray(ep_stats[int(e)][k][stat]).tolist() for e in df["episode_index"]]
        atomic_write_parquet(p, pa.Table.from_pandas(df, preserve_index=False))
    stats = load_stats(dst) or {}
    stats.update(aggregate_stats([{k: s[k] for k in recompute} for s in ep_stats.values()]) if ep_stats else {})
    write_stats(stats, dst)
    atomic_write_bytes(dst / "meta/info.json", json.dumps(info, indent=4).encode())


# ---------------------------------------------------------------------------------------------------------------
# Merge, delete, import
# ---------------------------------------------------------------------------------------------------------------


def _check_mergeable(sources: list[Path], infos: list[dict], ref: dict) -> None:
    """fps, robot type and observation / action specs must agree (before anything is written)."""
    for s, i in zip(sources[1:], infos[1:], strict=True):
        for attr in ("fps", "robot_type"):
            if i.get(attr) != infos[0].get(attr):
                raise DatasetMismatchError(f"{s}: {attr} {i.get(attr)!r}, {sources[0]} has {infos[0].get(attr)!r}")
    base = {k: v for k, v in ref.items() if k not in schema.DAGGER_KEYS}
    for s, i in zip(sources, infos, strict=True):
        diffs = feature_mismatches(
            base, {k: v for k, v in i["features"].items() if k not in schema.DAGGER_KEYS}, names=False
        )
        if diffs:
            raise DatasetMismatchError(f"cannot merge {s}: " + "; ".join(diffs))


def _stage_source(
    src: Path, info: dict, has_dagger: bool, ref: dict, stage: Path, n: int, round_: int | None, mode: str | None
) -> tuple[Path, pd.DataFrame]:
    """The folder to merge for one source (itself, or a backfilled copy in `stage`) and its episode table."""
    mode = mode or (None if has_dagger else ("rollout" if schema.INTERVENTION in info["features"] else "demo"))
    src_table = read_episode_table(src) if has_dagger and mode is None else None
    names_differ = any(
        info["features"].get(k, {}).get("names") != v.get("names") for k, v in ref.items() if k in info["features"]
    )
    root = src
    if mode is not None or round_ is not None or names_differ:
        root = stage / f"src{n}"
        _backfill_dataset(
            src,
            root,
            mode=mode,
            dagger_round=(round_ if round_ is not None else (0 if mode else None)),
            target_features=ref,
        )
    t = src_table if src_table is not None else derive_episode_table(root)
    if src_table is not None and round_ is not None:
        t = t.assign(dagger_round=int(round_))
    kind = {"demo": "demo", "rollout": "rollout", None: "dagger"}[mode]
    t = t.assign(source=[f"{kind}:{repo_id_of(src)}/{int(e)}" for e in t["episode_index"]])
    if mode == "demo":
        t = t.assign(strategy="demo")
    elif mode == "rollout":
        t = t.assign(strategy="lerobot_rollout_dagger")
    return root, t


def aggregate(
    sources: list[str | Path],
    out_root: str | Path,
    *,
    repo_id: str,
    rounds: list[int | None] | None = None,
    backfill: list[str | None] | None = None,
) -> Path:
    """Merge datasets into one new LeRobotDataset v3 at `out_root` (must not exist), with a consistent sidecar.

    Args:
        sources: dataset roots, in order (episodes are renumbered consecutively). Sources are never modified.
        repo_id: repo id of the result (local; nothing is pushed).
        rounds: per source, a round to assign to all its episodes (None: keep; plain demos default to 0).
        backfill: per source, how to fill missing DAgger columns: "demo" (default for a dataset without
            `intervention`: expert-labelled, no interventions, `control_source=expert`), "rollout" (a dataset with
            `intervention` only, as `lerobot-rollout --strategy.type=dagger` writes), or None (auto).
    Feature dtypes / shapes, fps and robot type must agree (names are taken from the first DAgger source);
    otherwise `DatasetMismatchError` before anything is written. LeRobot 0.6.1's stale meta pointers are
    repaired (`lerobot_compat.dataset_fixes`), so `delete_episodes` / `split_dataset` work on the result.
    """

    sources = [Path(s) for s in sources]
    out_root = Path(out_root)
    with DatasetLock(out_root, command=f"aggregate into {out_root}"):
        return _aggregate(sources, out_root, repo_id=repo_id, rounds=rounds, backfill=backfill)


def _aggregate(sources, out_root: Path, *, repo_id: str, rounds, backfill) -> Path:
    from lerobot.datasets import aggregate_datasets

    if out_root.exists():
        raise FileExistsError(f"{out_root} exists; aggregate writes a new dataset")
    if not sources:
        raise ValueError("aggregate() needs at least one source")
    rounds = list(rounds) if rounds is not None else [None] * len(sources)
    backfill = list(backfill) if backfill is not None else [None] * len(sources)
    if len(rounds) != len(sources) or len(backfill) != len(sources):
        raise ValueError("rounds / backfill must have one entry per source")
    infos = [json.loads((s / "meta/info.json").read_text()) for s in sources]
    has_dagger = [all(k in i["features"] for k in schema.DAGGER_KEYS) for i in infos]
    ref = next((i["features"] for i, d in zip(infos, has_dagger, strict=True) if d), infos[0]["features"])
    _check_mergeable(sources, infos, ref)
    with tempfile.TemporaryDirectory(dir=out_root.parent, prefix=f".{out_root.name}.stage-") as stage:
        staged = [
            _stage_source(s, i, d, ref, Path(stage), n, rounds[n], backfill[n])
            for n, (s, i, d) in enumerate(zip(sources, infos, has_dagger, strict=True))
        ]
        # LeRobot keys its metadata by repo_id; make them unique for the call.
        aggregate_datasets(
            [f"{repo_id_of(s)}_{n}" for n, s in enumerate(sources)],
            repo_id,
            roots=[root for root, _ in staged],
            aggr_root=out_root,
        )
    fix_meta_episode_pointers(out_root)
    restore_nans(out_root)
    offset, tables = 0, []
    for _, t in staged:
        t = t.copy()
        if len(t):
            t["episode_index"] = t["episode_index"] - t["episode_index"].min() + offset
        offset += len(t)
        tables.append(t)
    write_sidecar(out_root, table_rows(pd.concat(tables, ignore_index=True)))
    write_info_backup(out_root, repo_id)
    return out_root


#: LeRobot calls this operation "merge".
merge = aggregate


def delete_episodes(root: str | Path, episode_indices, out_root: str | Path, *, repo_id: str | None = None) -> Path:
    """Write a copy of the dataset at `root` without `episode_indices` to `out_root` (must not exist), with LeRobot's
    `dataset_tools.delete_episodes`, and carry the episode table over: the kept episodes' rows, renumbered like
    LeRobot renumbers the episodes (consecutively, in order). `root` is not modified.

    `repo_id` defaults to "<source repo_id>_del". Raises `ValueError` (LeRobot's) for unknown indices, an empty list
    or deleting every episode, before anything is written.
    """

    root, out_root = Path(root), Path(out_root)
    with DatasetLock(out_root, command=f"delete_episodes into {out_root}"):
        return _delete_episodes(root, episode_indices, out_root, repo_id)


def _delete_episodes(root: Path, episode_indices, out_root: Path, repo_id: str | None) -> Path:
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.dataset_tools import delete_episodes as lerobot_delete_episodes

    if out_root.exists():
        raise FileExistsError(f"{out_root} exists; delete_episodes writes a new dataset")
    drop = sorted({int(e) for e in episode_indices})
    table = read_episode_table(root)
    src_repo = repo_id_of(root)
    repo_id = repo_id or f"{src_repo}_del"
    ds = LeRobotDataset(src_repo, root=root, video_backend="pyav")
    lerobot_delete_episodes(ds, drop, output_dir=out_root, repo_id=repo_id)
    fix_meta_episode_pointers(out_root)
    restore_nans(out_root)
    kept = table[~table["episode_index"].isin(drop)].sort_values("episode_index").reset_index(drop=True)
    kept["episode_index"] = np.arange(len(kept), dtype=np.int64)
    write_sidecar(out_root, table_rows(kept))
    write_info_backup(out_root, repo_id)
    return out_root


def import_rollout_dataset(src: str | Path, out_root: str | Path, *, repo_id: str, dagger_round: int) -> Path:
    """Convert a dataset recorded by `lerobot-rollout --strategy.type=dagger` (per-frame `intervention` only) into a
    lerobot-dagger dataset at `out_root`: `intervention` frames become human corrections (`control_source=human`,
    `expert_labeled`, `expert_action=action`, `segment=correction`), the others policy steps
    (`policy_action=action`); every episode gets `dagger_round`. `src` is not modified."""
    info = json.loads((Path(src) / "meta/info.json").read_text())
    if schema.INTERVENTION not in info["features"]:
        raise ValueError(
            f"{src} has no 'intervention' feature; it is not a lerobot-rollout DAgger dataset "
            "(use aggregate(..., backfill=['demo']) for plain demonstrations)"
        )
    return aggregate([src], out_root, repo_id=repo_id, rounds=[dagger_round], backfill=["rollout"])
