"""Roll a lerobot-dagger dataset back to its last committed episode (after a crash or a kill).

An episode is committed when the sidecar `meta/dagger_episodes.parquet` that lists it replaces the previous one
(see `recorder`). Files of an episode that was being written when the process died are deleted, and `info.json` /
`stats.json` are rebuilt from the committed episodes. Nothing committed is ever deleted.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np

from lerobot_dagger.errors import DaggerError
from lerobot_dagger.provenance import INFO, atomic_write_bytes, read_info, read_sidecar_rows

logger = logging.getLogger(__name__)


def recover(root: str | Path) -> dict:
    """Roll a dataset back to its last committed episode; idempotent; returns a report of what it did.

    Removes staging leftovers (`images/`, temp dirs and files), files holding only uncommitted episodes (unreadable
    or not in the sidecar), and rebuilds `info.json` totals and `stats.json` from the committed episodes (from the
    backup `meta/dagger_info.json` when `info.json` is unreadable). A dataset with no sidecar (not written by the
    recorder) is left untouched apart from staging leftovers. Raises `DaggerError` if a file holds both committed
    and uncommitted episodes (never produced by the recorder): nothing committed is ever deleted.
    """
    root = Path(root)
    report = {"removed": [], "rolled_back_episodes": [], "rebuilt_info": False}
    _remove_staging(root, report)
    rows = read_sidecar_rows(root)
    if rows is None:
        return report
    committed = {int(r["episode_index"]) for r in rows}
    try:
        info = json.loads((root / INFO).read_text())
    except (OSError, json.JSONDecodeError):
        info = read_info(root)
        report["rebuilt_info"] = True
    ep_rows = _committed_episode_rows(root, committed, report)
    _remove_unreferenced(root, info, ep_rows, report)
    n_eps, n_frames = len(ep_rows), int(sum(r["length"] for r in ep_rows))
    if info["total_episodes"] != n_eps or info["total_frames"] != n_frames or report["rebuilt_info"]:
        _rebuild_info(root, info, ep_rows)
        report["rebuilt_info"] = True
    if report["removed"] or report["rebuilt_info"]:
        logger.warning("Recovered %s to %d committed episodes: %s", root, n_eps, report)
    return report


def _remove_staging(root: Path, report: dict) -> None:
    for d in [root / "images", *root.glob("tmp*")]:
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
            report["removed"].append(str(d.relative_to(root)))
    for p in (root / "meta").glob(".*.tmp-*"):
        p.unlink(missing_ok=True)


def _committed_episode_rows(root: Path, committed: set[int], report: dict) -> list[dict]:
    """Rows of `meta/episodes` of the committed episodes; files of uncommitted ones are deleted."""
    import pyarrow.parquet as pq

    ep_rows = []
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        try:
            t = pq.read_table(p).to_pylist()
        except Exception:  # a file without footer: the episode being written when the process died
            p.unlink()
            report["removed"].append(str(p.relative_to(root)))
            continue
        idx = {int(r["episode_index"]) for r in t}
        if idx <= committed:
            ep_rows += t
        elif idx & committed:
            raise DaggerError(f"{p} holds committed and uncommitted episodes {sorted(idx)}; refusing to repair")
        else:
            p.unlink()
            report["removed"].append(str(p.relative_to(root)))
            report["rolled_back_episodes"] += sorted(idx)
    ep_rows.sort(key=lambda r: r["episode_index"])
    on_disk = {int(r["episode_index"]) for r in ep_rows}
    if on_disk != committed:
        raise DaggerError(
            f"{root}: sidecar lists episodes {sorted(committed - on_disk)} that are not in meta/episodes; "
            "the dataset was edited outside lerobot-dagger"
        )
    return ep_rows


def _remove_unreferenced(root: Path, info: dict, ep_rows: list[dict], report: dict) -> None:
    """Delete data / video files no committed episode points at (leftovers of an uncommitted one)."""
    referenced = {root / info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
                  for r in ep_rows}
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    for r in ep_rows:
        for vk in video_keys:
            referenced.add(root / info["video_path"].format(
                video_key=vk, chunk_index=r[f"videos/{vk}/chunk_index"], file_index=r[f"videos/{vk}/file_index"]))
    for p in [*(root / "data").rglob("*.parquet"), *(root / "videos").rglob("*.mp4")]:
        if p not in referenced:
            p.unlink()
            report["removed"].append(str(p.relative_to(root)))


def _rebuild_info(root: Path, info: dict, ep_rows: list[dict]) -> None:
    """`info.json` totals and `stats.json` from the committed episodes' meta rows."""
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    n_eps = len(ep_rows)
    info["total_episodes"], info["total_frames"] = n_eps, int(sum(r["length"] for r in ep_rows))
    info["splits"] = {"train": f"0:{n_eps}"}
    atomic_write_bytes(root / INFO, json.dumps(info, indent=4).encode())
    ep_stats = [_unflatten_stats(r) for r in ep_rows]
    write_stats(aggregate_stats(ep_stats) if ep_stats else {}, root)


def _unflatten_stats(row: dict) -> dict:
    stats: dict[str, dict] = {}
    for k, v in row.items():
        if k.startswith("stats/") and v is not None:
            _, feat, stat = k.split("/", 2)
            stats.setdefault(feat, {})[stat] = np.asarray(v)
    return stats
