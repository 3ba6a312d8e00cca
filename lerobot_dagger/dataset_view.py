"""Replay a recorded DAgger dataset in rerun: one episode, or every episode of a round, back to back.

`visualize(root, episode=N | round=R, save=path)` / `lerobot-dagger viz DATASET ...` opens the dataset, picks the
episodes, and logs their frames with `rerun_logging.EpisodeLogger` (the live view's layout and entities); it
spawns the viewer, or writes an `.rrd` when `--save` is given or there is no display. The per-episode metadata
(round, strategy, params, success, counts) comes from `provenance.read_episode_table`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import rerun as rr
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_dagger.errors import (
    ConfigError,
    DaggerError,
    DatasetNotFoundError,
    EpisodeNotFoundError,
    MissingFeaturesError,
)
from lerobot_dagger.integrity import check_readable
from lerobot_dagger.provenance import read_episode_table
from lerobot_dagger.rerun_logging import (
    IMAGES_PREFIX,
    TIMELINE_FRAME,
    TIMELINE_INDEX,
    EpisodeLogger,
    build_blueprint,
    has_display,
)
from lerobot_dagger.schema import DAGGER_KEYS, EXECUTED_ACTION, MOTOR_NAMES

logger = logging.getLogger(__name__)

SUCCESS_KEY = "next.success"  # LeRobot's optional per-frame success flag
#: Episode-table columns renamed to the keys `EpisodeLogger.start_episode` takes.
_META_KEYS = {"dagger_round": "round", "strategy_params": "params"}


def episode_metadata(root: Path) -> dict[int, dict[str, Any]]:
    """episode_index → the metadata `EpisodeLogger.start_episode` shows: {episode_index, round, strategy, params,
    success, length, task, ...} from `read_episode_table` (unknown fields left out, params / extra JSON-decoded).

    Without a sidecar, `read_episode_table` derives the table from the per-frame columns and warns; here that
    warning is only worth a log line.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        table = read_episode_table(root)
    for w in caught:
        logger.info("%s", w.message)
    out: dict[int, dict[str, Any]] = {}
    for rec in table.to_dict("records"):
        ep = int(rec.pop("episode_index"))
        row: dict[str, Any] = {"episode_index": ep}
        for k, v in rec.items():
            k = _META_KEYS.get(k, k)
            if isinstance(v, (list, tuple, dict, np.ndarray)):
                row[k] = v
                continue
            if pd.isna(v):  # None, NaN, pd.NA (nullable seed / success)
                continue
            if isinstance(v, np.generic):
                v = v.item()
            if k in ("params", "extra") and isinstance(v, str):
                with contextlib.suppress(json.JSONDecodeError):
                    v = json.loads(v)
                if k == "extra" and (not v or not isinstance(v, Mapping)):
                    continue
            row[k] = v
        out[ep] = row
    return out


def _ranges(values: Iterable[int]) -> str:
    """'0–3, 5, 7–9' for a set of ints (for error messages)."""
    vals = sorted(set(values))
    if not vals:
        return "none"
    parts, start, prev = [], vals[0], vals[0]
    for v in vals[1:] + [None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(f"{start}" if start == prev else f"{start}–{prev}")
        if v is not None:
            start = prev = v
    return ", ".join(parts)


def resolve_dataset(dataset: str | Path, repo_id: str | None = None) -> tuple[Path, str]:
    """(root, repo_id) of a local dataset given as a path or as a repo id under `$HF_LEROBOT_HOME`."""
    path = Path(dataset).expanduser()
    if not (path / "meta" / "info.json").is_file():
        from lerobot.utils.constants import HF_LEROBOT_HOME

        candidate = Path(HF_LEROBOT_HOME) / str(dataset)
        if (candidate / "meta" / "info.json").is_file():
            path = candidate
        else:
            raise DatasetNotFoundError(
                f"no LeRobot dataset at {str(dataset)!r} (no meta/info.json there nor under {HF_LEROBOT_HOME})"
            )
    return path, repo_id or (str(dataset) if not Path(dataset).exists() else f"local/{path.name}")


def select_episodes(
    table: Mapping[int, Mapping[str, Any]], root: Path, episode: int | None, round: int | None  # noqa: A002
) -> tuple[list[int], str, str]:
    """(episodes, label, timeline) of the replay: `episode` (default 0) on `frame_index`, or round `round`'s
    episodes on `index`. Raises EpisodeNotFoundError (listing what exists) when there is no such episode / round."""
    all_eps = sorted(table)
    if round is not None:
        rounds = {int(v["round"]) for v in table.values() if v.get("round") is not None}
        episodes = [ep for ep in all_eps if table[ep].get("round") is not None and int(table[ep]["round"]) == round]
        if not episodes:
            raise EpisodeNotFoundError(f"round {round} not in dataset {str(root)!r} (rounds {_ranges(rounds)})")
        return episodes, f"round_{round}", TIMELINE_INDEX
    episode = 0 if episode is None else int(episode)
    if episode not in table:
        raise EpisodeNotFoundError(f"episode {episode} not in dataset {str(root)!r} (episodes {_ranges(all_eps)})")
    return [episode], f"episode_{episode}", TIMELINE_FRAME


def _motor_names(features: Mapping[str, Any]) -> Sequence[str]:
    names = (features.get(EXECUTED_ACTION) or features.get(ACTION) or {}).get("names") or MOTOR_NAMES
    if isinstance(names, Mapping):  # e.g. aloha hub sets: {"motors": [...]}
        names = next(iter(names.values()))
    return names


def _open_recording(app_id: str, recording_id: str, save: Path | None, blueprint: Any) -> rr.RecordingStream:
    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    if save is not None:
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(save), default_blueprint=blueprint)
    else:
        rec.spawn(default_blueprint=blueprint)
    return rec


def _frame(item: Mapping[str, Any], keys: Sequence[str]) -> dict[str, np.ndarray]:
    """A dataset item as the frame dict `EpisodeLogger.log_frame` takes (images as HWC uint8)."""
    frame = {}
    for k in keys:
        v = item[k]
        v = v.numpy() if hasattr(v, "numpy") else np.asarray(v)
        if k.startswith(IMAGES_PREFIX) and v.dtype != np.uint8:
            v = (np.clip(np.moveaxis(v, 0, -1), 0, 1) * 255).round().astype(np.uint8)
        frame[k] = v
    return frame


def _success(row: Mapping[str, Any], from_frames: bool | None, has_col: bool) -> bool | None:
    if row.get("success") is not None:
        return bool(row["success"])
    return from_frames if has_col else None


def _replay(ds: Any, log: EpisodeLogger, table: Mapping[int, Mapping[str, Any]]) -> None:
    """Log every frame of `ds` (a LeRobotDataset over the chosen episodes), episode by episode."""
    has_success_col = SUCCESS_KEY in ds.features
    shown = (OBS_STATE, OBS_ENV_STATE, ACTION, *DAGGER_KEYS)
    keys = [k for k in ds.features if k.startswith(IMAGES_PREFIX) or k in shown]
    current, success = None, None
    for i in range(len(ds)):
        item = ds[i]
        ep = int(item["episode_index"])
        if ep != current:
            if current is not None:
                log.end_episode(_success(table[current], success, has_success_col))
            current, success = ep, None
            log.start_episode(table.get(ep, {"episode_index": ep}), index=int(item["index"]))
        if has_success_col:
            success = bool(success) or bool(np.asarray(item[SUCCESS_KEY], dtype=np.float64).reshape(-1)[0])
        log.log_frame(_frame(item, keys), frame_index=int(item["frame_index"]), index=int(item["index"]))
    if current is not None:
        log.end_episode(_success(table[current], success, has_success_col))


def visualize(
    dataset: str | Path,
    *,
    episode: int | None = None,
    round: int | None = None,  # noqa: A002 (the CLI's word)
    save: Path | str | None = None,
    repo_id: str | None = None,
    spawn: bool | None = None,
) -> Path | None:
    """Replay one episode (or every episode of a DAgger round) of a dataset in rerun.

    Args:
        dataset: dataset root (a directory with `meta/info.json`) or a repo id under `$HF_LEROBOT_HOME`.
        episode: episode index (default 0 when `round` is None too).
        round: replay all episodes of this round back to back on the `index` timeline instead.
        save: write the recording to this `.rrd` instead of opening the viewer.
        repo_id: repo id to pass to LeRobot (default: derived from `dataset`).
        spawn: open the viewer (default: when `save` is None and there is a display). Without a display and
            without `save`, the recording goes to `./<dataset>_episode_<N>.rrd` / `_round_<R>.rrd`.

    Returns:
        The `.rrd` path written, or None when only the viewer was fed.

    Raises:
        DatasetNotFoundError: no dataset at `dataset`.
        MissingFeaturesError: the dataset has none of the DAgger features (plain LeRobot dataset).
        EpisodeNotFoundError: `episode` / `round` not in the dataset (the message lists what exists).
    """
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    if episode is not None and round is not None:
        raise ConfigError("pass either episode or round, not both")
    root, repo_id = resolve_dataset(dataset, repo_id)
    check_readable(root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    if not any(k in meta.features for k in DAGGER_KEYS):
        raise MissingFeaturesError(
            f"dataset {str(root)!r} has no DAgger features (expected {', '.join(DAGGER_KEYS)}; "
            f"it has {', '.join(sorted(meta.features))}); view plain datasets with lerobot-dataset-viz"
        )
    table = episode_metadata(root)
    episodes, label, timeline = select_episodes(table, root, episode, round)

    if spawn is None:
        spawn = save is None and has_display()
    if save is None and not spawn:
        save = Path.cwd() / f"{root.name}_{label}.rrd"
    save = Path(save) if save is not None else None
    cameras = [k[len(IMAGES_PREFIX) :] for k in meta.camera_keys]
    motor_names = _motor_names(meta.features)
    blueprint = build_blueprint(cameras, motor_names, env_state=OBS_ENV_STATE in meta.features, timeline=timeline)
    rec = _open_recording(f"lerobot_dagger/{repo_id}", f"{repo_id}/{label}", save, blueprint)

    # pyav: torchcodec needs FFmpeg libraries that are often missing (it then falls back noisily anyway).
    ds = LeRobotDataset(repo_id, root=root, episodes=episodes, video_backend="pyav")
    _replay(ds, EpisodeLogger(rec, motor_names, fps=meta.fps), table)
    rec.flush()
    if save is not None:
        rec.disconnect()
        return save
    return None


def main() -> int:
    """`lerobot-dagger viz DATASET [--episode N | --round R] [--save out.rrd]`."""
    import argparse

    parser = argparse.ArgumentParser(
        prog=sys.argv[0],
        description="Show a DAgger dataset's episode in rerun: cameras, joints with executed / policy / expert "
        "actions, control source and interventions, gate signal with thresholds, success and metadata.",
    )
    parser.add_argument("dataset", help="dataset root directory (or repo id under $HF_LEROBOT_HOME)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--episode", type=int, default=None, help="episode index (default 0)")
    group.add_argument("--round", type=int, default=None, help="show every episode of this DAgger round")
    parser.add_argument("--save", type=Path, default=None, help="write an .rrd instead of opening the viewer")
    parser.add_argument("--repo-id", default=None, help="repo id to hand LeRobot (default: derived from DATASET)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        out = visualize(args.dataset, episode=args.episode, round=args.round, save=args.save, repo_id=args.repo_id)
    except DaggerError as exc:
        print(f"lerobot-dagger viz: error: {exc}", file=sys.stderr)
        return 2
    if out is not None:
        print(f"wrote {out} (open it with: rerun {out})")
    return 0
