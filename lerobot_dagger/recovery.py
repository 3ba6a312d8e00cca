"""Bring a dataset back to a consistent state: the writers' rollback (`recover`) and `repair`.

An episode is committed when the sidecar `meta/dagger_episodes.parquet` that lists it replaces the previous one
(see `recorder`). `recover` is the cheap rollback every writer runs before it writes: it acts on `integrity.verify`,
deletes uncommitted files and rebuilds `info.json` / `stats.json` from the committed episodes (from the backup
`meta/dagger_info.json` when `info.json` is gone), and refuses a dataset with corrupt committed episodes, pointing
to `repair`. `repair` does the same under the writer lock and, only with `drop_corrupt=True`, drops the corrupt
committed episodes and renumbers the later ones (their files are rewritten, never their values).
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from lerobot_dagger.adoption import finish_adoption
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.integrity import DatasetCorruptError, IntegrityReport, episode_files, verify
from lerobot_dagger.provenance import INFO, atomic_write_bytes, atomic_write_parquet, read_sidecar_rows, write_sidecar

logger = logging.getLogger(__name__)


def recover(root: str | Path) -> dict:
    """Roll a dataset back to its last committed episode; idempotent; returns a report of what it did.

    The report: `removed` (files deleted, relative to root), `rolled_back_episodes` (uncommitted episode indices
    whose meta rows were readable), `rebuilt_info`, `adoption_finished` (the staged files of an interrupted
    in-place backfill it completed or deleted, `adoption.finish_adoption`). Raises `DatasetCorruptError`
    (nothing changed) when a committed episode is corrupt: only `repair --drop-corrupt` may drop committed data.
    """
    root = Path(root)
    finished = finish_adoption(root)  # an in-place backfill that a crash interrupted (`adoption`)
    rep = verify(root)
    if rep.corrupt:
        raise DatasetCorruptError(
            f"{rep.summary()}\nrefusing to write; run `lerobot-dagger repair {root} --drop-corrupt` to drop the "
            "corrupt episodes (it lists them first with `lerobot-dagger verify`)"
        )
    return _apply_lossless(root, rep) | {"adoption_finished": finished}


def repair(root: str | Path, *, drop_corrupt: bool = False) -> dict:
    """Repair the dataset at `root` under its writer lock; returns the report of `recover` plus `dropped_episodes`
    (original indices). Without `drop_corrupt`, a dataset with corrupt committed episodes raises
    `DatasetCorruptError` listing them and is left unchanged."""
    root = Path(root)
    with DatasetLock(root, command=f"lerobot-dagger repair {root}"):
        finish_adoption(root)
        rep = verify(root)
        dropped = []
        if rep.corrupt:
            if not drop_corrupt:
                raise DatasetCorruptError(
                    f"{rep.summary()}\ncommitted episodes {rep.corrupt_episodes} are corrupt; "
                    f"`lerobot-dagger repair {root} --drop-corrupt` drops them (and renumbers the later ones)"
                )
            dropped = _drop_episodes(root, rep)
            rep = verify(root)
            if rep.corrupt:
                raise DatasetCorruptError(f"{rep.summary()}\nstill corrupt after dropping episodes {dropped}")
        return _apply_lossless(root, rep) | {"dropped_episodes": dropped}


# ---------------------------------------------------------------------------------------------------------------


def _apply_lossless(root: Path, rep: IntegrityReport) -> dict:
    """Delete `rep.uncommitted`, rebuild info / stats when anything was inconsistent or removed."""
    import pyarrow.parquet as pq

    report = {"removed": [], "rolled_back_episodes": [], "rebuilt_info": False}
    for rel in rep.uncommitted + rep.leftovers:
        p = root / rel
        if rel.startswith("meta/episodes/"):
            with contextlib.suppress(Exception):  # a torn file: its episode index is unknown
                report["rolled_back_episodes"] += sorted(int(e) for e in pq.read_table(p)["episode_index"].to_pylist())
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        report["removed"].append(rel)
    if rep.inconsistent or rep.uncommitted:
        _rebuild_info(root, rep.info, rep.rows)
        report["rebuilt_info"] = True
        logger.warning("Recovered %s to %d committed episodes: %s", root, len(rep.rows), report)
    return report


def _rebuild_info(root: Path, info: dict, rows: list[dict]) -> None:
    """`info.json` totals and `stats.json` from the committed episodes' meta rows; `total_tasks` from the tasks."""
    import pandas as pd
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    n_eps = len(rows)
    info = dict(info)
    info["total_episodes"], info["total_frames"] = n_eps, int(sum(int(r["length"]) for r in rows))
    tasks = root / "meta/tasks.parquet"
    info["total_tasks"] = len(pd.read_parquet(tasks)) if tasks.exists() else 0
    info["splits"] = {"train": f"0:{n_eps}"}
    atomic_write_bytes(root / INFO, json.dumps(info, indent=4).encode())
    ep_stats = [_unflatten_stats(r) for r in rows]
    write_stats(aggregate_stats(ep_stats) if ep_stats else {}, root)


def _unflatten_stats(row: dict) -> dict:
    stats: dict[str, dict] = {}
    for k, v in row.items():
        if k.startswith("stats/") and v is not None:
            _, feat, stat = k.split("/", 2)
            stats.setdefault(feat, {})[stat] = np.asarray(v)
    return stats


def _drop_episodes(root: Path, rep: IntegrityReport) -> list[int]:
    """Delete the corrupt episodes' files and renumber the others to 0..n-1 (data `episode_index` / `index`
    columns, meta rows, sidecar). Returns the dropped (original) indices."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    dropped = sorted(rep.corrupt_episodes)
    keep = rep.rows  # readable committed rows, corrupt ones excluded, by episode index
    new_index = {int(r["episode_index"]): i for i, r in enumerate(keep)}
    shift, start = {}, 0  # old episode → (new episode, new dataset_from_index)
    for r in keep:
        shift[int(r["episode_index"])] = (new_index[int(r["episode_index"])], start)
        start += int(r["length"])
    logger.warning("Dropping corrupt episodes %s of %s (keeping %d)", dropped, root, len(keep))

    # Data files: files of kept episodes get renumbered columns; files only dropped episodes use are deleted.
    kept_data = {episode_files(root, rep.info, r)["data"] for r in keep}
    for p in (root / "data").rglob("*.parquet"):
        if p not in kept_data:
            p.unlink()
            continue
        t = pq.read_table(p)
        old_ep = t["episode_index"].to_numpy()
        keep_mask = np.isin(old_ep, list(shift))
        t = t.filter(pa.array(keep_mask))
        old_ep, frame = old_ep[keep_mask], t["frame_index"].to_numpy()
        new_ep = np.array([shift[int(e)][0] for e in old_ep], dtype=np.int64)
        new_idx = np.array([shift[int(e)][1] for e in old_ep], dtype=np.int64) + frame
        for name, values in (("episode_index", new_ep), ("index", new_idx)):
            i = t.schema.get_field_index(name)
            t = t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))
        atomic_write_parquet(p, t)
    # Videos only dropped episodes use.
    kept_videos = {v for r in keep for k, v in episode_files(root, rep.info, r).items() if k != "data"}
    for p in (root / "videos").rglob("*.mp4"):
        if p not in kept_videos:
            p.unlink()
    # Meta rows (the files keep their schema; only the three index columns change).
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        try:
            t = pq.read_table(p)
        except Exception:  # noqa: BLE001  (an unreadable meta file held only corrupt episodes)
            p.unlink()
            continue
        old_ep = t["episode_index"].to_numpy()
        t = t.filter(pa.array(np.isin(old_ep, list(shift))))
        if not t.num_rows:
            p.unlink()
            continue
        new = [shift[int(e)] for e in t["episode_index"].to_numpy()]
        starts = np.array([s for _, s in new], dtype=np.int64)
        for name, values in (("episode_index", np.array([e for e, _ in new], dtype=np.int64)),
                             ("dataset_from_index", starts),
                             ("dataset_to_index", starts + t["length"].to_numpy())):
            i = t.schema.get_field_index(name)
            t = t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))
        atomic_write_parquet(p, t)
    sidecar = read_sidecar_rows(root)
    if sidecar is not None:
        sidecar = [r | {"episode_index": shift[int(r["episode_index"])][0]} for r in sidecar
                   if int(r["episode_index"]) in shift]
        write_sidecar(root, sidecar)
    return dropped


def main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger repair DATASET [--drop-corrupt]`: exit 0 repaired (or nothing to do), 4 corrupt episodes
    left (without `--drop-corrupt`)."""
    import argparse
    import sys

    from lerobot_dagger.integrity import EXIT_CORRUPT

    ap = argparse.ArgumentParser(
        prog="lerobot-dagger repair",
        description="Roll a dataset back to its committed episodes (delete files of an interrupted write) and rebuild "
        "info.json / stats.json from them (from the backup meta/dagger_info.json where info.json is gone). Committed "
        "episodes are never deleted without --drop-corrupt.",
    )
    ap.add_argument("dataset", help="dataset root directory (the folder holding meta/)")
    ap.add_argument("--drop-corrupt", action="store_true",
                    help="drop committed episodes whose files are unreadable or inconsistent (listed first), "
                    "renumbering the later ones")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        report = repair(args.dataset, drop_corrupt=args.drop_corrupt)
    except DatasetCorruptError as e:
        print(f"lerobot-dagger repair: {e}", file=sys.stderr)
        return EXIT_CORRUPT
    for rel in report["removed"]:
        print(f"removed (uncommitted): {rel}")
    if report["dropped_episodes"]:
        print(f"dropped corrupt episodes {report['dropped_episodes']} (the later ones renumbered)")
    if report["rebuilt_info"]:
        print("rebuilt meta/info.json and meta/stats.json from the committed episodes")
    print(verify(args.dataset).summary())
    return 0
