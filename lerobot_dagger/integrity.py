"""Verify a LeRobotDataset v3 on disk: every committed file readable, counts and indices consistent.

`verify(root)` reads nothing it does not need (parquet footers, the three index columns, the meta rows) and
changes nothing. It sorts what it finds into three kinds, from cheapest to worst:

* **uncommitted**: files of an episode that was being written when a process died (not listed by the sidecar
  `meta/dagger_episodes.parquet`, the commit point), staging leftovers. A rollback deletes them; nothing committed
  is lost.
* **inconsistent**: `info.json` / `stats.json` disagree with the committed episodes, or `info.json` is gone (its
  backup `meta/dagger_info.json` holds it). Rebuilt from the committed episodes; nothing is lost.
* **corrupt**: a committed episode whose files are unreadable, missing or disagree with its meta row (frame count,
  `episode_index` / `frame_index` / `index` columns). Only dropping the episode repairs it.

Datasets without a sidecar (written by stock LeRobot) count every episode of `meta/episodes` as committed.
`recovery` acts on the report; `check_readable` is what reading commands call.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_dagger.dataset_lock import locked_by_another_process
from lerobot_dagger.errors import DaggerError, DatasetNotFoundError
from lerobot_dagger.provenance import INFO, INFO_BACKUP, SIDECAR

#: `verify`'s exit codes (`lerobot-dagger verify`): consistent, repairable without loss, committed data corrupt.
EXIT_OK, EXIT_REPAIRABLE, EXIT_CORRUPT = 0, 3, 4


class DatasetCorruptError(DaggerError, RuntimeError):
    """A dataset fails verification (the message lists the problems and the `lerobot-dagger repair` to run)."""


@dataclass
class IntegrityReport:
    """What `verify` found. Paths are relative to `root`; `rows` are the committed episodes' meta rows.

    Attributes:
        uncommitted: files of uncommitted episodes (a rollback deletes them).
        leftovers: staging folders / temp files (LeRobot's `images/`, `tmp*`); harmless to readers, not counted in
            `exit_code`, deleted by a rollback.
        inconsistent: descriptions of `info.json` / `stats.json` problems a rebuild fixes.
        corrupt: descriptions of committed files that are unreadable or wrong.
        corrupt_episodes: committed episode indices affected by `corrupt`.
        rows: meta rows (dicts, stats included) of the readable committed episodes, by episode index.
        info: `info.json`, or its backup when it is unreadable.
        has_sidecar: written by lerobot-dagger (else every meta episode counts as committed).
    """

    root: Path
    uncommitted: list[str] = field(default_factory=list)
    leftovers: list[str] = field(default_factory=list)
    inconsistent: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)
    corrupt_episodes: list[int] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    has_sidecar: bool = False

    @property
    def exit_code(self) -> int:
        if self.corrupt:
            return EXIT_CORRUPT
        return EXIT_REPAIRABLE if self.uncommitted or self.inconsistent else EXIT_OK

    @property
    def ok(self) -> bool:
        return self.exit_code == EXIT_OK

    def summary(self) -> str:
        """Human-readable lines: one per problem, or that the dataset is consistent."""
        n_frames = sum(int(r["length"]) for r in self.rows)
        lines = [f"{self.root}: {len(self.rows)} committed episodes, {n_frames} frames"]
        lines += [f"  uncommitted (rollback deletes it): {p}" for p in self.uncommitted]
        lines += [f"  staging leftover (harmless; rollback deletes it): {p}" for p in self.leftovers]
        lines += [f"  inconsistent (rebuilt from the committed episodes): {p}" for p in self.inconsistent]
        lines += [f"  CORRUPT: {p}" for p in self.corrupt]
        if self.ok:
            lines.append("  consistent: every committed file readable, counts and indices agree")
        return "\n".join(lines)


def episode_files(root: Path, info: dict, row: dict) -> dict[str, Path]:
    """The data and video files a meta-episodes `row` points at: {"data": path, "<video_key>": path, ...}."""
    files = {"data": root / info["data_path"].format(chunk_index=int(row["data/chunk_index"]),
                                                      file_index=int(row["data/file_index"]))}
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            files[key] = root / info["video_path"].format(video_key=key,
                                                          chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                                          file_index=int(row[f"videos/{key}/file_index"]))
    return files


def verify(root: str | Path) -> IntegrityReport:
    """Check the dataset at `root` (see the module docstring); changes nothing.

    Raises `DatasetNotFoundError` when `root` holds neither `meta/info.json` nor its backup.
    """
    import pyarrow.parquet as pq

    root = Path(root)
    rep = IntegrityReport(root)
    rep.info = _read_info(root, rep)
    rep.leftovers = _staging_leftovers(root)
    committed = _committed_indices(root, rep)

    # meta/episodes: each file's rows are committed, uncommitted, or (never written so) mixed.
    by_episode: dict[int, dict] = {}
    unreadable = []
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        try:
            rows = pq.read_table(p).to_pylist()
        except Exception:  # noqa: BLE001  (a torn or damaged file: which kind depends on what else is there)
            unreadable.append(p)
            continue
        idx = {int(r["episode_index"]) for r in rows}
        if committed is None or idx <= committed:
            by_episode.update({int(r["episode_index"]): r for r in rows})
        elif idx & committed:
            rep.corrupt.append(f"{_rel(p, root)} holds committed and uncommitted episodes {sorted(idx)}")
            rep.corrupt_episodes += sorted(idx & committed)
        else:
            rep.uncommitted.append(_rel(p, root))
    if committed is None:
        committed = set(by_episode)
        rep.corrupt += [f"{_rel(p, root)}: unreadable" for p in unreadable]
    missing = sorted(committed - set(by_episode) - set(rep.corrupt_episodes))
    if missing:
        where = f" (unreadable: {', '.join(_rel(p, root) for p in unreadable)})" if unreadable else ""
        rep.corrupt.append(f"committed episodes {missing} have no readable meta/episodes row{where}")
        rep.corrupt_episodes += missing
        rep.corrupt += [f"{_rel(p, root)}: unreadable" for p in unreadable]
    elif unreadable:  # every committed episode is accounted for: these belong to the episode being written
        rep.uncommitted += [_rel(p, root) for p in unreadable]

    _check_episode_files(root, rep, by_episode)
    rep.rows = [by_episode[e] for e in sorted(by_episode) if e not in set(rep.corrupt_episodes)]
    rep.corrupt_episodes = sorted(set(rep.corrupt_episodes))
    _check_totals(root, rep, sorted(by_episode))
    return rep


def check_readable(root: str | Path) -> IntegrityReport:
    """`verify` for reading commands: raise `DatasetCorruptError` (pointing to `lerobot-dagger repair`) unless the
    dataset is consistent. Uncommitted files are tolerated while another process holds the writer lock (they
    belong to the episode it is writing)."""
    rep = verify(root)
    writing = locked_by_another_process(root)
    if rep.corrupt or (not writing and not rep.ok):
        raise DatasetCorruptError(
            f"{rep.summary()}\nrun `lerobot-dagger repair {root}`"
            + (" --drop-corrupt` to drop the corrupt episodes (it lists them)" if rep.corrupt else "")
        )
    return rep


# ---------------------------------------------------------------------------------------------------------------


def _rel(p: Path, root: Path) -> str:
    return str(p.relative_to(root))


def _read_info(root: Path, rep: IntegrityReport) -> dict:
    try:
        return json.loads((root / INFO).read_text())
    except (OSError, json.JSONDecodeError) as e:
        problem = "missing" if isinstance(e, FileNotFoundError) else "unreadable"
    try:
        info = json.loads((root / INFO_BACKUP).read_text())["info"]
    except (OSError, json.JSONDecodeError, KeyError):
        raise DatasetNotFoundError(
            f"{root} is not a LeRobot dataset (no readable {INFO} and no {INFO_BACKUP})"
        ) from None
    rep.inconsistent.append(f"{INFO} {problem} (its backup {INFO_BACKUP} holds it)")
    return info


def _staging_leftovers(root: Path) -> list[str]:
    found = [d for d in [root / "images", *root.glob("tmp*")] if d.is_dir()]
    found += list((root / "meta").glob(".*.tmp-*"))
    return [_rel(p, root) for p in found]


def _committed_indices(root: Path, rep: IntegrityReport) -> set[int] | None:
    """Episode indices the sidecar lists, or None without a sidecar (stock datasets)."""
    import pandas as pd

    p = root / SIDECAR
    if not p.exists():
        return None
    rep.has_sidecar = True
    try:
        return {int(e) for e in pd.read_parquet(p, columns=["episode_index"])["episode_index"]}
    except Exception:  # noqa: BLE001
        rep.corrupt.append(f"{SIDECAR}: unreadable")
        return None


def _check_episode_files(root: Path, rep: IntegrityReport, by_episode: dict[int, dict]) -> None:
    """Data files: readable, row counts and the index columns as the meta rows say; videos present."""
    import pyarrow.parquet as pq

    referenced: dict[Path, list[dict]] = {}
    videos: set[Path] = set()
    for row in by_episode.values():
        files = episode_files(root, rep.info, row)
        referenced.setdefault(files.pop("data"), []).append(row)
        videos.update(files.values())
    bad: set[int] = set()
    for path, rows in sorted(referenced.items()):
        eps = sorted(int(r["episode_index"]) for r in rows)
        try:
            t = pq.read_table(path, columns=["episode_index", "frame_index", "index"])
        except Exception:  # noqa: BLE001
            rep.corrupt.append(f"{_rel(path, root)}: {'missing' if not path.exists() else 'unreadable'} "
                               f"(episodes {eps})")
            bad.update(eps)
            continue
        cols = {k: t[k].to_numpy() for k in ("episode_index", "frame_index", "index")}
        for r in rows:
            ep, n = int(r["episode_index"]), int(r["length"])
            sel = cols["episode_index"] == ep
            start = int(r["dataset_from_index"])
            if (
                int(sel.sum()) != n
                or (cols["frame_index"][sel] != np.arange(n)).any()
                or (cols["index"][sel] != np.arange(start, start + n)).any()
                or int(r["dataset_to_index"]) != start + n
            ):
                rep.corrupt.append(f"{_rel(path, root)}: episode {ep}'s frames disagree with its meta row "
                                   f"({int(sel.sum())} rows with episode_index={ep}, meta length {n})")
                bad.add(ep)
    for v in sorted(videos):
        if not v.is_file() or v.stat().st_size == 0:
            eps = sorted(e for e, r in by_episode.items() if v in episode_files(root, rep.info, r).values())
            rep.corrupt.append(f"{_rel(v, root)}: {'missing' if not v.exists() else 'empty'} (episodes {eps})")
            bad.update(eps)
    rep.corrupt_episodes += sorted(bad)
    on_disk = [*(root / "data").rglob("*.parquet"), *(root / "videos").rglob("*.mp4")]
    rep.uncommitted += [_rel(p, root) for p in sorted(on_disk) if p not in referenced and p not in videos]


def _check_totals(root: Path, rep: IntegrityReport, episodes: list[int]) -> None:
    import pandas as pd

    info = rep.info
    if episodes != list(range(len(episodes))):
        rep.corrupt.append(f"episode indices are not 0..{len(episodes) - 1}: {episodes}")
    n_eps, n_frames = len(rep.rows), sum(int(r["length"]) for r in rep.rows)
    if (info.get("total_episodes"), info.get("total_frames")) != (n_eps, n_frames) and not rep.corrupt:
        rep.inconsistent.append(f"{INFO} says {info.get('total_episodes')} episodes / {info.get('total_frames')} "
                                f"frames, the committed episodes are {n_eps} / {n_frames}")
    tasks = root / "meta/tasks.parquet"
    if tasks.exists():
        try:
            n_tasks = len(pd.read_parquet(tasks))
        except Exception:  # noqa: BLE001
            rep.corrupt.append("meta/tasks.parquet: unreadable")
            return
        if info.get("total_tasks") != n_tasks:
            rep.inconsistent.append(f"{INFO} says total_tasks={info.get('total_tasks')}, meta/tasks.parquet has "
                                    f"{n_tasks}")
    elif n_eps:
        rep.corrupt.append("meta/tasks.parquet: missing")
    if n_eps and not (root / "meta/stats.json").is_file():
        rep.inconsistent.append("meta/stats.json missing")


def main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger verify DATASET [--json]`: exit 0 consistent, 3 repairable without loss, 4 corrupt."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="lerobot-dagger verify",
        description="Check that every committed file of a dataset is readable and that frame counts and indices agree "
        "across data, meta/episodes, the episode table and info.json. Exit code: 0 consistent, 3 repairable without "
        "loss (`lerobot-dagger repair`), 4 committed episodes corrupt (`repair --drop-corrupt`).",
    )
    ap.add_argument("dataset", help="dataset root directory (the folder holding meta/)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    rep = verify(args.dataset)
    if args.json:
        doc = {k: getattr(rep, k) for k in ("uncommitted", "inconsistent", "corrupt", "corrupt_episodes")}
        print(json.dumps({"dataset": str(rep.root), "exit_code": rep.exit_code, "episodes": len(rep.rows), **doc},
                         indent=2))
    else:
        print(rep.summary())
        if not rep.ok:
            flag = " --drop-corrupt" if rep.corrupt else ""
            print(f"repair with: lerobot-dagger repair {args.dataset}{flag}")
    return rep.exit_code
