"""`DaggerRecorder`: write DAgger episodes into a LeRobotDataset v3 that stock LeRobot tools open.

Usage (the collection loop)::

    features = {**observation_features(7), **dagger_features()}
    with DaggerRecorder.create(root, repo_id="local/cube_r1", fps=50, features=features,
                               task="Transfer the cube") as rec:
        for ep in range(n):
            for t in range(T):
                rec.add_frame({**observation_to_frame(obs, features), "action": label, "intervention": ...})
            rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=ep, success=ok,
                                         checkpoint_path=ckpt, checkpoint_hash=checkpoint_hash(ckpt)))
        # close() (the `with` exit) waits for every queued episode and finalizes the dataset.

Contracts
---------
* `add_frame` validates synchronously (exact key set, shape, dtype, finiteness, enum ranges) and raises
  `FrameValidationError` naming the key; the frame is then *not* buffered and the episode buffer is kept, so the
  caller may `discard_episode()` or fix and continue. Frames are copied: the caller may reuse its arrays.
* `save_episode(meta)` hands the buffered episode to a background writer thread (``background=True``, the
  default) and returns at once; the episode is **durable when `flush()` (or `close()`) returns**. With
  ``background=False`` it is durable when `save_episode` returns. Writer errors are re-raised by the next call.
* Per-episode counts (expert labels, interventions, context switches, expert steps) are derived from the frames
  by `episode_counts` (pure); values given in `EpisodeMeta` must agree or `save_episode` raises.
* Crash safety (SIGKILL at any point): every episode is written to its *own* data / meta-episodes / video files,
  closed (parquet footer written) before it is committed; the commit point is the atomic replace of the sidecar
  table `meta/dagger_episodes.parquet`. `DaggerRecorder.open` (and `recover`) rolls a dataset back to its last
  committed episode: files of an uncommitted episode are deleted, `info.json` / `stats.json` are rebuilt. The
  partial in-memory episode is simply lost. (Not power-loss safe: nothing is fsync'ed.)
* Every resume in LeRobot 0.6.1 starts new files anyway; writing one file set per episode is the same layout
  that `resume()` after every episode would produce, and LeRobot's readers, `delete_episodes` and
  `split_dataset` work on it (tested).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.errors import DatasetMismatchError, DaggerError, FrameValidationError

logger = logging.getLogger(__name__)

SIDECAR = "meta/dagger_episodes.parquet"
INFO_BACKUP = "meta/dagger_info.json"
#: Columns of the sidecar table, in order (see `rounds.read_episode_table` for their meaning).
SIDECAR_COLUMNS = [
    "episode_index", "dagger_round", "strategy", "strategy_params", "checkpoint_path", "checkpoint_hash",
    "seed", "success", "length", "n_expert_labels", "n_interventions", "n_intervention_steps",
    "n_context_switches", "expert_steps", "task", "source", "recorded_at", "extra",
]
# Keys whose float values may be NaN (absent); observations, `action` and `executed_action` must be finite.
_NAN_ALLOWED = {schema.GATE_SCORE, schema.POLICY_ACTION, schema.EXPERT_ACTION}
_ENUMS = {schema.CONTROL_SOURCE: schema.ControlSource, schema.SEGMENT: schema.Segment}
_LEROBOT_DEFAULT = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


class RecorderStateError(DaggerError, RuntimeError):
    """The recorder was used out of order (e.g. `add_frame` after `close`, `save_episode` with no frames)."""


# ---------------------------------------------------------------------------------------------------------------
# Episode metadata and counts
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class EpisodeMeta:
    """Per-episode provenance, stored in the sidecar table `meta/dagger_episodes.parquet`.

    Attributes:
        round: DAgger round index (0 = initial demonstrations). Also written per frame as `dagger_round`.
        strategy: strategy name (e.g. "bc_demo", "dagger", "hg_dagger", "ensemble_dagger").
        strategy_params: JSON-serialisable parameters (β, thresholds, ...), stored as a JSON string.
        checkpoint_path / checkpoint_hash: the learner that acted (None for pure expert demos); use
            `rounds.checkpoint_hash(path)` for the hash ("sha256:<hex>" of model.safetensors).
        seed: env reset seed of the episode. success: task success at the end (None if unknown).
        n_expert_labels, n_interventions, n_intervention_steps, n_context_switches, expert_steps: leave None; the
            recorder derives them from the frames (`episode_counts`). A value given must equal the derived one.
        extra: any further JSON-serialisable per-episode data.
    """

    round: int = 0
    strategy: str = "unknown"
    strategy_params: dict = field(default_factory=dict)
    checkpoint_path: str | None = None
    checkpoint_hash: str | None = None
    seed: int | None = None
    success: bool | None = None
    n_expert_labels: int | None = None
    n_interventions: int | None = None
    n_intervention_steps: int | None = None
    n_context_switches: int | None = None
    expert_steps: int | None = None
    extra: dict = field(default_factory=dict)


COUNT_FIELDS = ("n_expert_labels", "n_interventions", "n_intervention_steps", "n_context_switches", "expert_steps")


def _runs(flags: np.ndarray) -> int:
    """Number of maximal runs of True in a 1-D bool array."""
    f = np.asarray(flags, dtype=bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def episode_counts(
    intervention: np.ndarray, control_source: np.ndarray, expert_labeled: np.ndarray
) -> dict[str, int]:
    """Derive the per-episode counts from per-frame columns (pure; each array has shape (T,) or (T, 1)).

    * `n_expert_labels`: frames whose `action` is an expert label (`expert_labeled`).
    * `n_interventions`: takeovers, i.e. maximal runs of `intervention == True`.
    * `n_intervention_steps`: frames with `intervention == True`.
    * `n_context_switches`: frames where `control_source` differs from the previous frame.
    * `expert_steps`: frames where the executed action did not come from the policy
      (`control_source != POLICY`: expert, human or β-mix expert) — "expert time" in steps (÷ fps for seconds).
    """
    cs = np.asarray(control_source).reshape(-1)
    return {
        "n_expert_labels": int(np.count_nonzero(np.asarray(expert_labeled, dtype=bool))),
        "n_interventions": _runs(intervention),
        "n_intervention_steps": int(np.count_nonzero(np.asarray(intervention, dtype=bool))),
        "n_context_switches": int(np.count_nonzero(cs[1:] != cs[:-1])) if cs.size > 1 else 0,
        "expert_steps": int(np.count_nonzero(cs != int(schema.ControlSource.POLICY))),
    }


def sidecar_row(episode_index: int, length: int, task: str, meta: EpisodeMeta, source: str = "recorded") -> dict:
    """One sidecar row (a dict keyed by `SIDECAR_COLUMNS`) for an episode with complete counts in `meta`."""
    return {
        "episode_index": int(episode_index),
        "dagger_round": int(meta.round),
        "strategy": str(meta.strategy),
        "strategy_params": json.dumps(meta.strategy_params, sort_keys=True, default=_json_default),
        "checkpoint_path": None if meta.checkpoint_path is None else str(meta.checkpoint_path),
        "checkpoint_hash": meta.checkpoint_hash,
        "seed": None if meta.seed is None else int(meta.seed),
        "success": None if meta.success is None else bool(meta.success),
        "length": int(length),
        **{k: int(getattr(meta, k)) for k in COUNT_FIELDS},
        "task": task,
        "source": source,
        "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "extra": json.dumps(meta.extra, sort_keys=True, default=_json_default),
    }


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


# ---------------------------------------------------------------------------------------------------------------
# Sidecar I/O (atomic)
# ---------------------------------------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)  # atomic on POSIX: readers see the old or the new file, never a torn one


def write_sidecar(root: Path, rows: list[dict]) -> None:
    """Atomically (re)write `meta/dagger_episodes.parquet` from rows (dicts keyed by `SIDECAR_COLUMNS`)."""
    import io

    df = sidecar_frame(rows)
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    (Path(root) / "meta").mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(Path(root) / SIDECAR, buf.getvalue())


def sidecar_frame(rows: list[dict]):
    """Rows → a DataFrame with the sidecar's column order and nullable dtypes."""
    import pandas as pd

    df = pd.DataFrame(rows, columns=SIDECAR_COLUMNS)
    ints = ["episode_index", "dagger_round", "length", *COUNT_FIELDS]
    df[ints] = df[ints].astype("int64")
    df["seed"] = df["seed"].astype("Int64")
    df["success"] = df["success"].astype("boolean")
    for c in ("strategy", "strategy_params", "checkpoint_path", "checkpoint_hash", "task", "source", "recorded_at", "extra"):
        df[c] = df[c].astype("string")
    return df.sort_values("episode_index").reset_index(drop=True)


def read_sidecar_rows(root: Path) -> list[dict] | None:
    """The sidecar rows as dicts, or None if the dataset has no sidecar."""
    import pandas as pd

    p = Path(root) / SIDECAR
    if not p.exists():
        return None
    df = pd.read_parquet(p)
    rows = df.astype(object).where(df.notna(), None).to_dict("records")
    return rows


# ---------------------------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------------------------


def feature_mismatches(expected: dict[str, dict], actual: dict[str, dict]) -> list[str]:
    """Human-readable differences between two LeRobot feature dicts (dtype, shape, names; video info ignored)."""
    diffs = []
    exp = {k: v for k, v in expected.items() if k not in _LEROBOT_DEFAULT}
    act = {k: v for k, v in actual.items() if k not in _LEROBOT_DEFAULT}
    for k in sorted(set(exp) - set(act)):
        diffs.append(f"feature {k!r} missing from the dataset")
    for k in sorted(set(act) - set(exp)):
        diffs.append(f"dataset has extra feature {k!r}")
    for k in sorted(set(exp) & set(act)):
        for attr in ("dtype", "shape", "names"):
            e, a = exp[k].get(attr), act[k].get(attr)
            if attr == "shape":
                e, a = tuple(e or ()), tuple(a or ())
            if e != a:
                diffs.append(f"feature {k!r}: {attr} {a!r} in the dataset, {e!r} requested")
    return diffs


def _check_features(features: dict[str, dict]) -> None:
    missing = [k for k in (schema.ACTION, *schema.DAGGER_KEYS) if k not in features]
    if missing:
        raise DatasetMismatchError(
            f"features lack the DAgger keys {missing}; build them with "
            "`{**schema.observation_features(...), **schema.dagger_features()}`"
        )
    for k in (schema.ACTION, *schema.DAGGER_KEYS):
        want = schema.dagger_features()[k]
        if features[k]["dtype"] != want["dtype"] or (
            tuple(features[k]["shape"]) != tuple(want["shape"]) and features[k]["dtype"] != "float32"
        ):
            raise DatasetMismatchError(f"feature {k!r} must have dtype {want['dtype']!r}, shape {want['shape']}")


class FrameValidator:
    """Validates and normalises one frame against LeRobot feature specs (see module docstring for the rules).

    `__call__(frame)` returns a new dict of numpy arrays with exactly the dtype/shape of the spec (float64 input is
    cast to float32; Python bool/int/float scalars are accepted for shape-(1,) features) or raises
    `FrameValidationError` naming the key. `task` (str) and `dagger_round` are optional.
    """

    def __init__(self, features: dict[str, dict]):
        self.features = {k: v for k, v in features.items() if k not in _LEROBOT_DEFAULT}
        self.required = set(self.features) - {schema.DAGGER_ROUND}

    def __call__(self, frame: dict) -> dict:
        keys = set(frame) - {"task"}
        missing, extra = self.required - keys, keys - set(self.features)
        if missing or extra:
            raise FrameValidationError(
                f"frame keys do not match the dataset features: missing {sorted(missing)}, unexpected {sorted(extra)}"
            )
        if "task" in frame and not isinstance(frame["task"], str):
            raise FrameValidationError(f"frame key 'task' must be a str, got {type(frame['task']).__name__}")
        out = {}
        for key in keys:
            out[key] = self._value(key, frame[key])
        return out

    def _value(self, key: str, value: Any) -> np.ndarray:
        spec = self.features[key]
        dtype, shape = spec["dtype"], tuple(spec["shape"])
        if hasattr(value, "detach"):  # torch tensor
            value = value.detach().cpu().numpy()
        arr = np.asarray(value)
        if dtype in ("video", "image"):
            if arr.dtype != np.uint8:
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected uint8 (H, W, 3) image")
            if arr.shape != shape:
                raise FrameValidationError(f"frame key {key!r}: shape {arr.shape}, expected {shape} (H, W, C)")
            return np.array(arr, copy=True)
        if arr.shape == () and shape == (1,):
            arr = arr.reshape(1)
        if arr.shape != shape:
            raise FrameValidationError(f"frame key {key!r}: shape {arr.shape}, expected {shape}")
        kind = arr.dtype.kind
        if dtype == "bool":
            if kind != "b":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected bool")
        elif dtype.startswith("int"):
            if kind not in "iu":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected {dtype} (integer)")
        elif dtype.startswith("float"):
            if kind not in "fiu":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected {dtype} (float)")
        else:
            raise FrameValidationError(f"frame key {key!r}: feature dtype {dtype!r} is not supported by the recorder")
        arr = np.array(arr, dtype=np.dtype(dtype), copy=True)
        if dtype.startswith("float"):
            bad = np.isinf(arr) if key in _NAN_ALLOWED else ~np.isfinite(arr)
            if bad.any():
                what = "inf" if key in _NAN_ALLOWED else "NaN/inf"
                raise FrameValidationError(
                    f"frame key {key!r}: {int(bad.sum())} {what} value(s) at index {np.flatnonzero(bad)[:5].tolist()}"
                )
        if key in _ENUMS:
            valid = {int(m) for m in _ENUMS[key]}
            if int(arr[0]) not in valid:
                raise FrameValidationError(
                    f"frame key {key!r}: value {int(arr[0])} is not a {_ENUMS[key].__name__} ({sorted(valid)})"
                )
        return arr


# ---------------------------------------------------------------------------------------------------------------
# LeRobot 0.6.1 internals used by the writer
# ---------------------------------------------------------------------------------------------------------------


def _install_fast_embed_images() -> None:
    """Skip LeRobot's per-row `embed_images` map for tables without image columns (~1 s of a 1.2 s save).

    `embed_table_storage` is a no-op for tables without Image/Audio/Video features, so skipping the row-wise
    `datasets.map` is behaviour-preserving; tables with images still go through the original.
    """
    import datasets
    import lerobot.datasets.dataset_writer as dw

    if getattr(dw.embed_images, "_dagger_fast", False):
        return
    original = dw.embed_images

    def embed_images(dataset):
        if not any(isinstance(f, datasets.Image) for f in dataset.features.values()):
            return dataset
        return original(dataset)

    embed_images._dagger_fast = True
    dw.embed_images = embed_images


def _rotate_files(ds) -> None:
    """Close the data / meta-episodes parquet writers and make the next episode start new files.

    After this the last episode is complete on disk (parquet footers written, meta row flushed), and the next
    `save_episode` behaves exactly as the first one after `LeRobotDataset.resume`: new data, meta-episodes and video
    files. (`meta.episodes` is only read for `[-1]` by the 0.6.1 writer in that state, so a one-row stand-in
    avoids reloading the episodes table after every episode.)
    """
    w, m = ds.writer, ds.meta
    w.close_writer()
    m._close_writer()  # flushes the metadata buffer, writes the footer
    last = {k: (v[0] if isinstance(v, list) else v) for k, v in m.latest_episode.items() if not k.startswith("stats/")}
    m.episodes = [last]
    m.latest_episode = None
    w._latest_episode = None


# ---------------------------------------------------------------------------------------------------------------
# Recovery
# ---------------------------------------------------------------------------------------------------------------


def recover(root: str | Path) -> dict:
    """Roll a dataset back to its last committed episode (see module docstring); idempotent; returns a report.

    Removes staging leftovers (`images/`, temp dirs), files holding only uncommitted episodes (unreadable or not in
    the sidecar), and rebuilds `info.json` totals and `stats.json` from the committed episodes. A dataset with
    no sidecar (not written by the recorder) is left untouched apart from staging leftovers. Raises if a file holds
    both committed and uncommitted episodes (never produced by the recorder): nothing committed is ever deleted.
    """
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    root = Path(root)
    report = {"removed": [], "rolled_back_episodes": [], "rebuilt_info": False}
    for d in [root / "images", *root.glob("tmp*")]:
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
            report["removed"].append(str(d.relative_to(root)))
    for p in (root / "meta").glob(".*.tmp-*"):
        p.unlink(missing_ok=True)
    rows = read_sidecar_rows(root)
    if rows is None:
        return report
    committed = {int(r["episode_index"]) for r in rows}

    info_path = root / "meta/info.json"
    try:
        info_dict = json.loads(info_path.read_text())
    except (OSError, json.JSONDecodeError):
        info_dict = json.loads((root / INFO_BACKUP).read_text())["info"]
        report["rebuilt_info"] = True

    # Episode rows actually on disk.
    ep_rows, keep_meta_files = [], set()
    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        try:
            t = pq.read_table(p).to_pylist()
        except Exception:  # a file without footer: the episode being written when the process died
            p.unlink()
            report["removed"].append(str(p.relative_to(root)))
            continue
        idx = {int(r["episode_index"]) for r in t}
        if idx <= committed:
            keep_meta_files.add(p)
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

    # Data / video files not referenced by a committed episode are leftovers of an uncommitted one.
    referenced = {root / info_dict["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]) for r in ep_rows}
    video_keys = [k for k, f in info_dict["features"].items() if f["dtype"] == "video"]
    for r in ep_rows:
        for vk in video_keys:
            referenced.add(root / info_dict["video_path"].format(
                video_key=vk, chunk_index=r[f"videos/{vk}/chunk_index"], file_index=r[f"videos/{vk}/file_index"]))
    for p in [*(root / "data").rglob("*.parquet"), *(root / "videos").rglob("*.mp4")]:
        if p not in referenced:
            p.unlink()
            report["removed"].append(str(p.relative_to(root)))

    n_eps = len(ep_rows)
    n_frames = int(sum(r["length"] for r in ep_rows))
    changed = (info_dict["total_episodes"] != n_eps or info_dict["total_frames"] != n_frames or report["rebuilt_info"])
    if changed:
        info_dict["total_episodes"], info_dict["total_frames"] = n_eps, n_frames
        info_dict["splits"] = {"train": f"0:{n_eps}"}
        _atomic_write_bytes(info_path, json.dumps(info_dict, indent=4).encode())
        ep_stats = [_unflatten_stats(r) for r in ep_rows]
        stats = aggregate_stats(ep_stats) if ep_stats else {}
        write_stats(stats, root)
        report["rebuilt_info"] = True
    if report["removed"] or report["rebuilt_info"]:
        logger.warning("Recovered %s to %d committed episodes: %s", root, n_eps, report)
    return report


def _unflatten_stats(row: dict) -> dict:
    stats: dict[str, dict] = {}
    for k, v in row.items():
        if k.startswith("stats/") and v is not None:
            _, feat, stat = k.split("/", 2)
            stats.setdefault(feat, {})[stat] = np.asarray(v)
    return stats


def _write_info_backup(root: Path, repo_id: str) -> None:
    """Atomically copy `info.json` (written non-atomically by LeRobot) to `meta/dagger_info.json`."""
    info = json.loads((root / "meta/info.json").read_text())
    doc = {"format": "lerobot-dagger", "version": 1, "repo_id": repo_id, "info": info}
    _atomic_write_bytes(root / INFO_BACKUP, json.dumps(doc, indent=2).encode())


# ---------------------------------------------------------------------------------------------------------------
# The recorder
# ---------------------------------------------------------------------------------------------------------------


class DaggerRecorder:
    """Records DAgger episodes into a LeRobotDataset v3 (see the module docstring for the contracts).

    Build with `DaggerRecorder.create(...)` (new dataset) or `DaggerRecorder.open(...)` (append); use as a context
    manager or call `close()`.
    """

    def __init__(self, ds, *, task: str, background: bool, queue_size: int):
        self._ds = ds
        self.root = Path(ds.root)
        self.repo_id = ds.repo_id
        self.fps = int(ds.meta.fps)
        self.features = {k: v for k, v in ds.meta.features.items() if k not in _LEROBOT_DEFAULT}
        self.task = task
        self._validate = FrameValidator(self.features)
        self._frames: list[dict] = []
        self._rows = read_sidecar_rows(self.root) or []
        self._next_episode = int(ds.meta.total_episodes)
        self._closed = False
        self._error: BaseException | None = None
        self._background = background
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._thread = None
        if background:
            self._thread = threading.Thread(target=self._worker, name="dagger-recorder", daemon=True)
            self._thread.start()

    # -- construction ------------------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        root: str | Path,
        *,
        repo_id: str,
        fps: int,
        features: dict[str, dict],
        robot_type: str = "aloha",
        task: str = "",
        use_videos: bool = True,
        background: bool = True,
        queue_size: int = 2,
        vcodec: str | None = None,
        image_writer_threads: int = 0,
    ) -> DaggerRecorder:
        """Create a new dataset at `root` (must not exist).

        Args:
            features: LeRobot feature specs: observations + `schema.dagger_features()` (action included).
            fps: control frequency in Hz (timestamps are frame_index / fps).
            task: the default language instruction of every frame (a frame may override it with a "task" key).
            use_videos: camera features of dtype "video" are encoded to MP4; pass image features
                (`observation_features(..., use_videos=False)`) to store PNGs inside the parquet files instead.
            background: save episodes in a writer thread (durable at `flush()`), else synchronously.
            queue_size: episodes that may wait for the writer before `save_episode` blocks (bounds memory).
            vcodec: video codec for camera streams (LeRobot's default "libsvtav1" when None; e.g. "h264").
        """
        from lerobot.datasets import LeRobotDataset

        _check_features(features)
        root = Path(root)
        if root.exists():
            raise FileExistsError(f"{root} exists; use DaggerRecorder.open({str(root)!r}) to append to it")
        _install_fast_embed_images()
        kwargs = {}
        if vcodec:
            from lerobot.configs import RGBEncoderConfig

            kwargs["rgb_encoder"] = RGBEncoderConfig(vcodec=vcodec)
        ds = LeRobotDataset.create(
            repo_id=repo_id, fps=fps, features=features, root=root, robot_type=robot_type, use_videos=use_videos,
            image_writer_threads=image_writer_threads, batch_encoding_size=1, video_backend="pyav", **kwargs,
        )
        _write_info_backup(root, repo_id)
        write_sidecar(root, [])
        return cls(ds, task=task, background=background, queue_size=queue_size)

    @classmethod
    def open(
        cls,
        root: str | Path,
        *,
        features: dict[str, dict] | None = None,
        fps: int | None = None,
        robot_type: str | None = None,
        task: str | None = None,
        background: bool = True,
        queue_size: int = 2,
        vcodec: str | None = None,
        image_writer_threads: int = 0,
    ) -> DaggerRecorder:
        """Open an existing dataset to append episodes (LeRobot `resume`).

        `task` defaults to the dataset's most recently added task. The requested `features` / `fps` /
        `robot_type` (when given) are compared with the dataset's first; any
        difference raises `DatasetMismatchError` listing all of them, before anything is written. The dataset is
        then rolled back to its last committed episode (`recover`), e.g. after a crash.
        """
        from lerobot.datasets import LeRobotDataset

        root = Path(root)
        info_path = root / "meta/info.json"
        if not info_path.exists() and not (root / INFO_BACKUP).exists():
            raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
        try:
            info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError):
            info = json.loads((root / INFO_BACKUP).read_text())["info"]
        diffs = []
        if fps is not None and int(info["fps"]) != int(fps):
            diffs.append(f"fps {info['fps']} in the dataset, {fps} requested")
        if robot_type is not None and info.get("robot_type") != robot_type:
            diffs.append(f"robot_type {info.get('robot_type')!r} in the dataset, {robot_type!r} requested")
        if features is not None:
            diffs += feature_mismatches(features, info["features"])
        if diffs:
            raise DatasetMismatchError(f"cannot append to {root}: " + "; ".join(diffs))
        _check_features(info["features"])
        if not (root / SIDECAR).exists():
            # A DAgger-featured dataset written by other tools: adopt its episodes as committed.
            from lerobot_dagger.rounds import derive_episode_table

            write_sidecar(root, derive_episode_table(root, source="adopted").to_dict("records"))
        recover(root)
        _install_fast_embed_images()
        kwargs = {}
        if vcodec:
            from lerobot.configs import RGBEncoderConfig

            kwargs["rgb_encoder"] = RGBEncoderConfig(vcodec=vcodec)
        ds = LeRobotDataset.resume(
            _repo_id_of(root), root=root, video_backend="pyav",
            image_writer_threads=image_writer_threads, batch_encoding_size=1, **kwargs,
        )
        if task is None:
            task = str(ds.meta.tasks.index[-1]) if ds.meta.tasks is not None and len(ds.meta.tasks) else ""
        return cls(ds, task=task, background=background, queue_size=queue_size)

    # -- frames ------------------------------------------------------------------------------------------------

    def add_frame(self, frame: dict) -> None:
        """Validate and buffer one frame (observation keys, `action`, DAgger keys; optional `task`, `dagger_round`).

        Raises `FrameValidationError` (naming the key) without buffering the frame.
        """
        self._check_open()
        self._frames.append(self._validate(frame) | ({"task": frame["task"]} if "task" in frame else {}))

    @property
    def num_buffered_frames(self) -> int:
        """Frames of the current (unsaved) episode."""
        return len(self._frames)

    def discard_episode(self) -> None:
        """Drop the buffered frames of the current episode (nothing of it was written)."""
        self._frames = []

    def save_episode(self, meta: EpisodeMeta | None = None, *, wait: bool = False) -> int:
        """Queue the buffered episode for writing and return its episode index.

        Durable when it returns if `wait=True` or the recorder is synchronous (`background=False`), otherwise when
        `flush()` / `close()` returns. Counts in `meta` are derived from the frames (`episode_counts`); a count given
        that differs raises `ValueError`. `dagger_round` frames are filled from `meta.round` (or must equal it).
        """
        self._check_open()
        if not self._frames:
            raise RecorderStateError("save_episode() with no buffered frames")
        meta = dataclasses.replace(meta or EpisodeMeta())
        frames, self._frames = self._frames, []
        col = lambda k: np.stack([f[k] for f in frames]).reshape(-1)  # noqa: E731
        counts = episode_counts(col(schema.INTERVENTION), col(schema.CONTROL_SOURCE), col(schema.EXPERT_LABELED))
        for k, v in counts.items():
            given = getattr(meta, k)
            if given is not None and int(given) != v:
                self._frames = frames  # keep the episode: the caller may fix the meta and retry
                raise ValueError(f"EpisodeMeta.{k}={given} but the frames give {v}; leave it None to derive it")
            setattr(meta, k, v)
        rnd = np.array([int(meta.round)], dtype=np.int64)
        for i, f in enumerate(frames):
            if schema.DAGGER_ROUND in f and int(f[schema.DAGGER_ROUND][0]) != int(meta.round):
                self._frames = frames
                raise ValueError(f"frame {i}: dagger_round={int(f[schema.DAGGER_ROUND][0])} but EpisodeMeta.round={meta.round}")
            f[schema.DAGGER_ROUND] = rnd
            f.setdefault("task", self.task)
        ep = self._next_episode
        self._next_episode += 1
        if self._background:
            self._queue.put((ep, frames, meta))
            if wait:
                self.flush()
        else:
            self._write_episode(ep, frames, meta)
        return ep

    # -- writer ------------------------------------------------------------------------------------------------

    def _worker(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:  # after a failure, later episodes are not written (they'd be misnumbered)
                    self._write_episode(*item)
            except BaseException as e:  # noqa: BLE001  (re-raised in the caller's thread)
                logger.exception("Writing an episode failed")
                self._error = e
            finally:
                self._queue.task_done()

    def _write_episode(self, ep: int, frames: list[dict], meta: EpisodeMeta) -> None:
        ds = self._ds
        if ds.meta.total_episodes != ep:
            raise DaggerError(f"internal: writing episode {ep} but the dataset has {ds.meta.total_episodes}")
        tasks = {f["task"] for f in frames}
        for f in frames:
            ds.add_frame(dict(f))  # LeRobot pops "task" from the dict it gets
        ds.save_episode()
        _rotate_files(ds)
        _write_info_backup(self.root, self.repo_id)
        row = sidecar_row(ep, len(frames), tasks.pop() if len(tasks) == 1 else json.dumps(sorted(tasks)), meta)
        self._rows.append(row)
        write_sidecar(self.root, self._rows)  # the commit point

    def _raise_pending_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise DaggerError(f"writing a queued episode failed: {err!r}; later queued episodes were not written") from err

    def flush(self) -> None:
        """Block until every queued episode is durable; re-raise a writer error."""
        if self._background and self._thread is not None:
            self._queue.join()
        self._raise_pending_error()

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderStateError("the recorder is closed")
        self._raise_pending_error()

    # -- lifecycle ---------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Write every queued episode, finalize the dataset; drops (and logs) an unsaved partial episode."""
        if self._closed:
            return
        self._closed = True
        if self._frames:
            logger.warning("close(): discarding %d frames of an unsaved episode", len(self._frames))
            self._frames = []
        try:
            if self._thread is not None:
                self._queue.put(None)
                self._thread.join()
        finally:
            self._ds.finalize()
            self._ds.meta.episodes = None  # drop the one-row stand-in (see _rotate_files)
        self._raise_pending_error()

    def __enter__(self) -> DaggerRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __del__(self):
        # Never finalize from GC on a live writer thread; close() is the contract.
        pass


def _repo_id_of(root: Path) -> str:
    """LeRobot needs a repo_id even for local datasets; a recorder dataset keeps it in its info backup."""
    try:
        return json.loads((root / INFO_BACKUP).read_text()).get("repo_id") or f"local/{root.name}"
    except (OSError, json.JSONDecodeError):
        return f"local/{root.name}"
