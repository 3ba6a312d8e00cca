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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import adoption, schema
from lerobot_dagger.adoption import BACKFILL_MODES, EPISODE_FILLED, backfill_mode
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
from lerobot_dagger.validation import feature_mismatches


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
# Backfill (into a copy)
# ---------------------------------------------------------------------------------------------------------------


def copy_dataset(src: Path, dst: Path) -> None:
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


def _backfill_dataset(src: Path, dst: Path, *, mode: str | None, dagger_round: int | None,
                      target_features: dict[str, dict] | None, robot_type: str | None) -> None:
    """Copy `src` to `dst`, adding missing DAgger columns (per `mode`), setting `dagger_round` (if given), the
    feature `names` of `target_features` (`adoption.backfill`) and `robot_type`."""
    from lerobot.datasets.io_utils import write_stats

    copy_dataset(src, dst)
    info, stats, _ = adoption.backfill(dst, mode=mode, dagger_round=dagger_round, target_features=target_features,
                                       write=atomic_write_parquet)
    info["robot_type"] = robot_type
    write_stats(stats, dst)
    atomic_write_bytes(dst / "meta/info.json", json.dumps(info, indent=4).encode())


# ---------------------------------------------------------------------------------------------------------------
# Merge, delete, import
# ---------------------------------------------------------------------------------------------------------------


def _check_mergeable(sources: list[Path], infos: list[dict], ref: dict) -> None:
    """fps, robot type (unset takes the others') and observation / action specs must agree (before anything is
    written)."""
    for s, i in zip(sources[1:], infos[1:], strict=True):
        for attr in ("fps", "robot_type"):
            a, b = i.get(attr), infos[0].get(attr)
            if a != b and not (attr == "robot_type" and None in (a, b)):
                raise DatasetMismatchError(f"{s}: {attr} {a!r}, {sources[0]} has {b!r}")
    skip = {*schema.DAGGER_KEYS, *EPISODE_FILLED}  # backfilled where a source lacks them
    base = {k: v for k, v in ref.items() if k not in skip}
    for s, i in zip(sources, infos, strict=True):
        diffs = feature_mismatches(base, {k: v for k, v in i["features"].items() if k not in skip}, names=False)
        if diffs:
            raise DatasetMismatchError(f"cannot merge {s}: " + "; ".join(diffs))


@dataclass(frozen=True)
class SourcePlan:
    """How one source of a merge is taken: as it is (`mode` None) or backfilled ("dataset" / "rollout")."""

    root: Path
    mode: str | None
    added: list[str]
    episodes: int
    frames: int
    round: int | None

    def describe(self) -> str:
        adds = f"adds {', '.join(self.added)}"
        what = (f"backfilled as {'imported demonstrations' if self.mode == 'dataset' else 'lerobot-rollout DAgger'} "
                f"(mode {self.mode!r}; {adds})" if self.mode else
                "a lerobot-dagger dataset" + (f" ({adds})" if self.added else ""))
        rnd = f", every episode as round {self.round}" if self.round is not None else ""
        return f"{self.root}: {self.episodes} episodes, {self.frames} frames: {what}{rnd}"


def merge_plan(sources, *, rounds=None, backfill=None) -> list[SourcePlan]:
    """What `aggregate` does with each source (nothing is written); raises its errors for mismatched sources."""
    sources = [Path(s) for s in sources]
    if not sources:
        raise ValueError("a merge needs at least one source")
    rounds = list(rounds) if rounds is not None else [None] * len(sources)
    backfill = list(backfill) if backfill is not None else [None] * len(sources)
    if len(rounds) != len(sources) or len(backfill) != len(sources):
        raise ValueError("rounds / backfill must have one entry per source")
    for s in sources:
        if not (s / "meta/info.json").is_file():
            raise FileNotFoundError(f"{s} is not a LeRobot dataset (no meta/info.json)")
    infos = [json.loads((s / "meta/info.json").read_text()) for s in sources]
    modes = [b or backfill_mode(i) for b, i in zip(backfill, infos, strict=True)]
    for b in backfill:
        if b is not None and b not in BACKFILL_MODES:
            raise ValueError(f"backfill mode {b!r}; expected one of {BACKFILL_MODES} or None")
    ref = merge_features(infos, modes)
    _check_mergeable(sources, infos, ref)
    return [SourcePlan(s, m, [k for k in (*schema.DAGGER_KEYS, *EPISODE_FILLED) if k in ref and k not in i["features"]],
                       int(i["total_episodes"]), int(i["total_frames"]), r if r is not None else (0 if m else None))
            for s, i, m, r in zip(sources, infos, modes, rounds, strict=True)]


def merge_features(infos: list[dict], modes: list[str | None]) -> dict:
    """The merged dataset's features: the first plugin dataset's (else the first source's), plus the
    `EPISODE_FILLED` features any source has (filled in for the others)."""
    ref = next((i["features"] for i, m in zip(infos, modes, strict=True) if m is None), infos[0]["features"])
    filled = {k: v for i in infos for k, v in i["features"].items() if k in EPISODE_FILLED and k not in ref}
    return {**ref, **filled}


def _stage_source(plan: SourcePlan, info: dict, ref_info: dict, stage: Path, n: int) -> tuple[Path, pd.DataFrame]:
    """The folder to merge for one source (itself, or a backfilled copy in `stage`) and its episode table."""
    src, mode, ref = plan.root, plan.mode, ref_info["features"]
    lacks_filled = any(k in ref and k not in info["features"] for k in EPISODE_FILLED)
    src_table = read_episode_table(src) if mode is None else None
    names_differ = any(
        info["features"].get(k, {}).get("names") != v.get("names") for k, v in ref.items() if k in info["features"]
    )
    robot_differs = info.get("robot_type") != ref_info.get("robot_type")
    root = src
    if mode is not None or plan.round is not None or names_differ or robot_differs or lacks_filled:
        root = stage / f"src{n}"
        _backfill_dataset(src, root, mode=mode, dagger_round=plan.round, target_features=ref,
                          robot_type=ref_info.get("robot_type") or info.get("robot_type"))
    t = src_table if src_table is not None else derive_episode_table(root)
    if src_table is not None and plan.round is not None:
        t = t.assign(dagger_round=int(plan.round))
    kind = {"dataset": "dataset", "rollout": "rollout", None: "dagger"}[mode]
    t = t.assign(source=[f"{kind}:{repo_id_of(src)}/{int(e)}" for e in t["episode_index"]])
    if mode == "dataset":
        t = t.assign(strategy="imported")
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
        backfill: per source, how to fill missing DAgger columns (`adoption.backfill_columns`): "dataset"
            (default for a dataset without `intervention`: imported demonstrations, `control_source=dataset`, no
            interventions), "rollout" (a dataset with `intervention` only, as `lerobot-rollout
            --strategy.type=dagger` writes), or None (auto).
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
    plans = merge_plan(sources, rounds=rounds, backfill=backfill)
    infos = [json.loads((s / "meta/info.json").read_text()) for s in sources]
    ref_info = next((i for i, p in zip(infos, plans, strict=True) if p.mode is None), infos[0])
    ref_info = {**ref_info, "features": merge_features(infos, [p.mode for p in plans]), "robot_type": ref_info.get(
        "robot_type") or next((i.get("robot_type") for i in infos if i.get("robot_type")), None)}
    with tempfile.TemporaryDirectory(dir=out_root.parent, prefix=f".{out_root.name}.stage-") as stage:
        staged = [_stage_source(p, i, ref_info, Path(stage), n) for n, (p, i) in enumerate(zip(plans, infos,
                                                                                             strict=True))]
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
            "(use aggregate(..., backfill=['dataset']) for plain demonstrations)"
        )
    return aggregate([src], out_root, repo_id=repo_id, rounds=[dagger_round], backfill=["rollout"])


# ---------------------------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------------------------


def _report_written(out: Path) -> None:
    table = read_episode_table(out)
    rounds = ", ".join(f"round {r}: {n}" for r, n in table.groupby("dagger_round").size().items())
    print(f"wrote {out}: {len(table)} episodes, {int(table['length'].sum())} frames ({rounds})")


def merge_main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger merge A B ... --out C`: one new dataset from plain LeRobot datasets and plugin datasets."""
    import argparse
    import sys

    from lerobot_dagger.errors import ConfigError

    ap = argparse.ArgumentParser(
        prog="lerobot-dagger merge",
        description="Merge LeRobot datasets into a new one (the sources are not changed): plugin datasets as they "
        "are; plain ones (stock LeRobot demo sets) backfilled as imported demonstrations (control_source=dataset, no "
        "label of the plugin's expert claimed, round 0 unless --rounds); datasets with only LeRobot's intervention "
        "column as lerobot-rollout DAgger rounds. Prints what it does with each source before writing.",
    )
    ap.add_argument("sources", nargs="+", type=Path, help="dataset folders, in order (episodes are renumbered)")
    ap.add_argument("--out", type=Path, required=True, help="the new dataset's folder (must not exist)")
    ap.add_argument("--repo-id", default=None, help="repo id of the result (default: local/<out folder name>)")
    ap.add_argument("--rounds", type=int, nargs="+", default=None,
                    help="one round index per source for all its episodes (default: kept; plain sets 0)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        plans = merge_plan(args.sources, rounds=args.rounds)
        for plan in plans:
            print(plan.describe())
        aggregate(args.sources, args.out, repo_id=args.repo_id or f"local/{args.out.name}", rounds=args.rounds)
    except ValueError as e:
        raise ConfigError(str(e)) from e
    _report_written(args.out)
    return 0


def import_main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger import SRC --out C --round R`: a `lerobot-rollout` DAgger dataset as a plugin dataset."""
    import argparse
    import sys

    from lerobot_dagger.errors import ConfigError

    ap = argparse.ArgumentParser(
        prog="lerobot-dagger import",
        description="Convert a dataset recorded by `lerobot-rollout --strategy.type=dagger` (per-frame intervention "
        "only) into a new lerobot-dagger dataset: intervention frames become human corrections (labels), the others "
        "policy steps. The source is not changed.",
    )
    ap.add_argument("source", type=Path, help="the lerobot-rollout dataset folder")
    ap.add_argument("--out", type=Path, required=True, help="the new dataset's folder (must not exist)")
    ap.add_argument("--round", type=int, default=1, help="round index of every imported episode (default: 1)")
    ap.add_argument("--repo-id", default=None, help="repo id of the result (default: local/<out folder name>)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if args.round < 0:
        raise ConfigError(f"--round={args.round} is invalid; expected an integer >= 0")
    try:
        import_rollout_dataset(args.source, args.out, repo_id=args.repo_id or f"local/{args.out.name}",
                               dagger_round=args.round)
    except ValueError as e:
        raise ConfigError(str(e)) from e
    _report_written(args.out)
    return 0
