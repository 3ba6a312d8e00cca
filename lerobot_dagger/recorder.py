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
* Speed: `add_frame` copies each frame straight into preallocated per-episode columns (no per-frame dicts, no
  LeRobot `add_frame`). For datasets without image / video features the episode files are written by the recorder's
  own writer (`direct_writer`, default there): the same data / meta-episodes parquet files (schema, metadata,
  values), the same `info.json` / `stats.json` bytes as LeRobot's `save_episode` (tested against it), with the
  episode stats vectorised (`episode_stats`, bit-identical to `compute_episode_stats`); it replaces `info.json` /
  `stats.json` atomically. Camera datasets go through LeRobot's writer (PNG staging, video encoding).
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
#: GIL switch interval (s) while the background writer works (`sys.setswitchinterval`; restored after each episode).
WRITER_SWITCH_INTERVAL = 0.0005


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
    """Atomically (re)write `meta/dagger_episodes.parquet` from rows (dicts keyed by `SIDECAR_COLUMNS`).

    The file is what `sidecar_frame(rows).to_parquet(index=False)` writes (same arrow schema, pandas metadata and
    values), built with pyarrow directly (~10x faster than through pandas).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema, conv = _sidecar_schema()
    rows = sorted(rows, key=lambda r: int(r["episode_index"]))
    cols = {c: [None if (v := r.get(c)) is None or _isna(v) else f(v) for r in rows] for c, f in conv.items()}
    table = pa.Table.from_pydict(cols, schema=schema)
    out = pa.BufferOutputStream()
    pq.write_table(table, out)
    (Path(root) / "meta").mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(Path(root) / SIDECAR, out.getvalue().to_pybytes())


_SIDECAR_SCHEMA = None


def _sidecar_schema():
    """The arrow schema (with pandas metadata) pandas gives `sidecar_frame(...)` (it does not depend on the rows),
    and a Python converter per column."""
    global _SIDECAR_SCHEMA
    if _SIDECAR_SCHEMA is None:
        import pyarrow as pa

        schema = pa.Schema.from_pandas(sidecar_frame([]), preserve_index=False)
        conv = {f.name: (int if pa.types.is_integer(f.type) else bool if pa.types.is_boolean(f.type) else str)
                for f in schema}
        _SIDECAR_SCHEMA = (schema, conv)
    return _SIDECAR_SCHEMA


def _isna(v) -> bool:
    """NaN / pd.NA (a pandas round trip's missing values)."""
    if isinstance(v, (str, int)):
        return False
    try:
        return bool(v != v)
    except (TypeError, ValueError):
        return True  # pd.NA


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
# The episode buffer (validates while it copies each frame into preallocated columns)
# ---------------------------------------------------------------------------------------------------------------


class _EpisodeBuffer:
    """Columnar buffer of the current episode: `add(frame)` validates one frame against the feature specs while
    copying it into row `n` of preallocated per-key arrays, and only then advances `n`, so a rejected frame leaves no
    trace. Float features of one dtype share one (capacity, width) block (finite-required keys first, NaN-allowed keys
    last), so finiteness is two `np.isfinite` / `np.isinf` calls per frame; shape-(1,) features are (capacity, 1)
    columns. Anything off the fast path (non-ndarray values, other dtypes/shapes, a failed check) goes through
    `FrameValidator._value`, which accepts what it accepts and raises the message naming the key.
    Images / video frames are kept as per-frame copies (they go through LeRobot's encoder).
    """

    def __init__(self, validator: FrameValidator, capacity: int = 256):
        self._v = validator
        feats = validator.features
        self.required = [k for k in feats if k != schema.DAGGER_ROUND]
        self._n_required = len(self.required)
        self.image_keys = [k for k in self.required if feats[k]["dtype"] in ("image", "video")]
        self._spec = {}  # key -> (shape, allowed dtype kinds)
        for k in self.required:
            dt = feats[k]["dtype"]
            kinds = "b" if dt == "bool" else ("iu" if dt.startswith("int") else ("fiu" if dt.startswith("float") else ""))
            self._spec[k] = (tuple(feats[k]["shape"]), kinds)
        floats = [k for k in self.required if feats[k]["dtype"].startswith("float")]
        self._float_groups = []  # (dtype, [keys], n_finite_width)
        for dt in dict.fromkeys(feats[k]["dtype"] for k in floats):
            keys = [k for k in floats if feats[k]["dtype"] == dt]
            keys = [k for k in keys if k not in _NAN_ALLOWED] + [k for k in keys if k in _NAN_ALLOWED]
            nf = sum(int(np.prod(feats[k]["shape"])) for k in keys if k not in _NAN_ALLOWED)
            self._float_groups.append((np.dtype(dt), keys, nf))
        self._others = [k for k in self.required if k not in floats and k not in self.image_keys]
        self._array_keys = [k for k in self.required if k not in self.image_keys]
        self._enums = [(k, {int(m) for m in _ENUMS[k]}) for k in self.required if k in _ENUMS]
        self._alloc(capacity)

    def _alloc(self, capacity: int, keep: int = 0) -> None:
        feats = self._v.features
        old = getattr(self, "cols", None)
        self.capacity = capacity
        self.cols: dict[str, np.ndarray] = {}
        self._blocks = []
        for dt, keys, nf in self._float_groups:
            widths = [int(np.prod(feats[k]["shape"])) for k in keys]
            block = np.empty((capacity, sum(widths)), dt)
            off = 0
            for k, w in zip(keys, widths, strict=True):
                self.cols[k] = block[:, off:off + w]
                off += w
            self._blocks.append((block, nf))
        for k in self._others:
            self.cols[k] = np.empty((capacity, *feats[k]["shape"]), np.dtype(feats[k]["dtype"]))
        self._plan = [(k, self.cols[k], *self._spec[k]) for k in self._array_keys]
        self._checks = [(block, block[:, :nf], nf, block[:, nf:], nf < block.shape[1]) for block, nf in self._blocks]
        if old is not None and keep:
            for k, a in old.items():
                self.cols[k][:keep] = a[:keep]
        if old is None or not keep:
            self.n = 0
            self.images = {k: [] for k in self.image_keys}
            self.tasks: dict[int, str] = {}
            self.rounds: dict[int, int] = {}

    def reset(self) -> None:
        """Drop the buffered frames."""
        self._alloc(max(256, self.capacity))

    def take(self) -> tuple[int, dict[str, np.ndarray], dict[str, list], dict[int, str], dict[int, int]]:
        """Hand the episode over (views of this episode's arrays) and start a fresh buffer."""
        n, cols, images, tasks, rounds = self.n, self.cols, self.images, self.tasks, self.rounds
        out = {k: a[:n] for k, a in cols.items()}
        self._alloc(max(256, n + 16))
        return n, out, images, tasks, rounds

    def restore(self, n, cols, images, tasks, rounds) -> None:
        """Undo `take` (the caller could not save the episode)."""
        self._alloc(max(256, n + 16))
        for k, a in cols.items():
            self.cols[k][:n] = a
        self.n, self.images, self.tasks, self.rounds = n, images, tasks, rounds

    def add(self, frame: dict) -> None:
        n = self.n
        if n == self.capacity:
            self._alloc(2 * self.capacity, keep=n)
        has_task, has_round = "task" in frame, schema.DAGGER_ROUND in frame
        if len(frame) - has_task - has_round != self._n_required:
            self._v(frame)  # raises the missing / unexpected key message
        slow = self._v._value
        ndarray = np.ndarray
        try:
            for key, col, shape, kinds in self._plan:
                v = frame[key]
                if type(v) is ndarray and v.shape == shape and v.dtype.kind in kinds:
                    col[n] = v
                else:
                    col[n] = slow(key, v)
            imgs = {k: slow(k, frame[k]) for k in self.image_keys}
        except KeyError:
            self._v(frame)  # raises the missing key message
            raise
        count, isfinite, isinf = np.count_nonzero, np.isfinite, np.isinf
        for block, finite, nf, nan_ok, has_nan_ok in self._checks:
            if count(isfinite(finite[n])) != nf or (has_nan_ok and count(isinf(nan_ok[n]))):
                for key, col, _, _ in self._plan:  # find the key; the slow path raises naming it
                    if col.base is block:
                        slow(key, frame[key])
                raise FrameValidationError("frame has non-finite float values")  # not reached
        for key, valid in self._enums:
            if int(self.cols[key][n, 0]) not in valid:
                slow(key, frame[key])
        if has_task:
            task = frame["task"]
            if not isinstance(task, str):
                raise FrameValidationError(f"frame key 'task' must be a str, got {type(task).__name__}")
        rnd = slow(schema.DAGGER_ROUND, frame[schema.DAGGER_ROUND]) if has_round else None
        # -- accepted: commit the row
        for k, a in imgs.items():
            self.images[k].append(a)
        if has_task:
            self.tasks[n] = task
        if rnd is not None:
            self.rounds[n] = int(rnd[0])
        self.n = n + 1


# ---------------------------------------------------------------------------------------------------------------
# Episode statistics (vectorised, bit-identical to LeRobot 0.6.1's `compute_episode_stats` for non-image features)
# ---------------------------------------------------------------------------------------------------------------

_NUM_QUANTILE_BINS = 5000  # RunningQuantileStats' default


def _linspace_at(start: np.ndarray, stop: np.ndarray, j: np.ndarray, num: int) -> np.ndarray:
    """`np.linspace(start[d], stop[d], num)[j[..., d]]` per dimension d, without building the (d, num) array.

    Follows numpy 2's linspace arithmetic exactly (per scalar call: `j * step + start`, or `j / div * delta + start`
    when the step underflows to 0, and `stop` at `j == num - 1`), in the dtype of `start`.
    """
    dt = start.dtype
    div = num - 1
    delta = np.subtract(stop, start, dtype=dt)
    step = delta / div
    jf = j.astype(dt)
    with np.errstate(all="ignore"):
        out = np.where(step == 0, (jf / dt.type(div)) * delta + start, jf * step + start)
    return np.where(j == div, stop, out).astype(dt, copy=False)


def _group_stats(items: list[tuple[str, np.ndarray]], quantiles: list[float], scalar: bool) -> dict | None:
    """LeRobot's `get_feature_stats(arr, axis=0, keepdims=arr.ndim == 1)` (N >= 2) for several features at once.

    `items`: (key, batch) with batch the (N, d) array RunningQuantileStats sees, all of one dtype and all with d > 1
    or all with d == 1 (`scalar`). Means are reduced in the layout numpy reduces LeRobot's per-feature arrays in (so the float
    sums are the same: row-sequential for d > 1, pairwise over contiguous columns for d == 1); min / max / std
    and the 5000-bin histogram quantiles are elementwise per dimension: each sample's bin is found arithmetically,
    then corrected against the exact linspace edges, and the quantile bins are read from the sorted bin indices
    instead of per-dimension `np.histogram` + `cumsum` + `searchsorted`.
    """
    nb = _NUM_QUANTILE_BINS
    n = items[0][1].shape[0]
    widths = [b.shape[1] for _, b in items]
    batch = items[0][1] if len(items) == 1 else np.concatenate([b for _, b in items], axis=1)
    d = batch.shape[1]
    # (min / max too: which of 0.0 / -0.0 wins depends on the order)
    if scalar and d > 1:  # d == 1 features: numpy reduces an (N, 1) array as a contiguous run, as rows of (d, N)
        cols = np.ascontiguousarray(batch.T)
        mean, mos = np.mean(cols, axis=1), np.mean(cols**2, axis=1)
        mn, mx = np.min(cols, axis=1), np.max(cols, axis=1)
    else:
        mean, mos = np.mean(batch, axis=0), np.mean(batch**2, axis=0)
        mn, mx = np.min(batch, axis=0), np.max(batch, axis=0)
    mean += (mean - mean) * (n / n)  # RunningQuantileStats.update's running-mean step (same values recomputed)
    mos += (mos - mos) * (n / n)
    lo, hi = mn - 1e-10, mx + 1e-10  # np.linspace(min - 1e-10, max + 1e-10, nb + 1) per dimension
    # Bin of each sample: np.histogram's rule e[i] <= x < e[i+1] (last bin closed); x outside [e[0], e[nb]] dropped.
    with np.errstate(all="ignore"):
        lo64, hi64 = lo.astype(np.float64), hi.astype(np.float64)
        est = np.floor((batch.astype(np.float64) - lo64) / (hi64 - lo64) * nb)
    est = np.clip(np.nan_to_num(est, nan=nb - 1, posinf=nb - 1, neginf=0), 0, nb - 1).astype(np.intp)
    for _ in range(16):
        low = batch < _linspace_at(lo, hi, est, nb + 1)
        high = (est < nb - 1) & (batch >= _linspace_at(lo, hi, est + 1, nb + 1))
        if not (low.any() or high.any()):
            break
        est = np.clip(est - low + high, 0, nb - 1)
    else:  # pragma: no cover  (never seen; keep LeRobot's answer rather than a wrong one)
        return None
    valid = (batch >= lo) & (batch <= hi)
    nan_dims = np.isnan(mn)  # NaN edges: np.histogram puts exactly the NaN samples into the last bin
    if nan_dims.any():
        isnan = np.isnan(batch)
        valid = np.where(nan_dims, isnan, valid)
        est = np.where(nan_dims & isnan, nb - 1, est)
    s = np.sort(np.where(valid, est, nb + 1), axis=0)  # sorted bin indices, dropped samples last
    m = valid.sum(axis=0)
    rows = np.arange(d)
    std = np.sqrt(np.maximum(0, mos - mean**2))
    qs = {}
    for q in quantiles:
        target = q * n
        k = int(np.ceil(target))
        # searchsorted(cumsum(hist), target): the first bin whose cumulative count reaches k = the k-th smallest bin
        idx = np.zeros(d, np.intp) if k <= 0 else np.where(k <= m, s[min(k, n) - 1, rows], nb)
        i0 = np.minimum(idx, nb - 1)
        cb = (s < idx).sum(axis=0).astype(np.float64)  # cumsum[idx - 1]
        cib = (s == idx).sum(axis=0).astype(np.float64)  # cumsum[idx] - cumsum[idx - 1]
        e_i, e_n = _linspace_at(lo, hi, i0, nb + 1), _linspace_at(lo, hi, i0 + 1, nb + 1)
        with np.errstate(all="ignore"):
            interp = e_i.astype(np.float64) + ((target - cb) / cib) * (e_n - e_i).astype(np.float64)
        at_start, at_end = idx == 0, idx >= nb
        plain = (at_start | at_end | (cib == 0))
        qs[f"q{int(q * 100):02d}"] = (np.where(at_start, lo, np.where(at_end, hi, e_i)), plain, interp)
    out, off = {}, 0
    for (key, b), w in zip(items, widths, strict=True):
        sl = slice(off, off + w)
        off += w
        st = {"min": mn[sl].copy(), "max": mx[sl].copy(), "mean": mean[sl].copy(), "std": std[sl].copy(),
              "count": np.array([n])}
        for name, (plain_v, plain, interp) in qs.items():
            res = np.where(plain[sl], plain_v[sl].astype(np.float64), interp[sl])
            # np.array() of the per-dimension scalars: edge dtype if no dimension interpolated, else float64
            st[name] = res.astype(lo.dtype) if plain[sl].all() else res
        out[key] = st
    return out


def episode_stats(data: dict[str, np.ndarray], features: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """Per-episode stats of numeric columns, equal (values, dtypes, shapes, key order) to LeRobot 0.6.1's
    `compute_episode_stats(data, features)`, ~10x faster; image / video columns are not supported here.

    `data`: key -> (N,) or (N, d) array, as LeRobot's episode buffer holds them (shape-(1,) features as (N,)).
    """
    from lerobot.datasets.compute_stats import DEFAULT_QUANTILES, compute_episode_stats, get_feature_stats

    if any(features[k]["dtype"] in ("image", "video") for k in data):
        raise ValueError("episode_stats handles numeric features only")
    keys = [k for k in data if features[k]["dtype"] not in ("string", "language")]
    if not keys or len(data[keys[0]]) < 2:
        return compute_episode_stats(data, features)
    groups: dict[tuple, list] = {}
    out: dict[str, dict] = {}
    for k in keys:
        arr = np.asarray(data[k])
        if arr.ndim > 2:
            out[k] = get_feature_stats(arr, axis=0, keepdims=False, quantile_list=DEFAULT_QUANTILES)
            continue
        batch = arr.reshape(-1, 1) if arr.ndim == 1 else arr
        batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
        groups.setdefault((batch.dtype, batch.shape[1] == 1), []).append((k, batch))
    for (_, scalar), items in groups.items():
        res = _group_stats(items, DEFAULT_QUANTILES, scalar)
        for k, _b in items:
            one_d = np.asarray(data[k]).ndim == 1
            if res is None:
                out[k] = get_feature_stats(np.asarray(data[k]), axis=0, keepdims=one_d, quantile_list=DEFAULT_QUANTILES)
            else:
                out[k] = {name: (v if name == "count" or not one_d else v.reshape(1)) for name, v in res[k].items()}
    return {k: out[k] for k in keys}


# ---------------------------------------------------------------------------------------------------------------
# The direct episode writer (numeric features; what LeRobot 0.6.1's `save_episode` + `_rotate_files` write)
# ---------------------------------------------------------------------------------------------------------------


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    from lerobot.datasets.utils import update_chunk_file_indices

    return update_chunk_file_indices(int(chunk), int(file), int(chunks_size))


class _DirectWriter:
    """Writes one episode's data file, meta-episodes file, tasks, `info.json` and `stats.json` exactly as LeRobot
    0.6.1's `DatasetWriter.save_episode` followed by `_rotate_files` does for a dataset without image / video
    features (same files, schemas, parquet options, values and stats), without building a HF `Dataset` per episode
    or looking up the task of every frame. Keeps `ds.meta` (info, tasks, stats) current, as LeRobot does.
    """

    def __init__(self, ds):
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        self.ds = ds
        m = ds.meta
        self.features = m.features
        self.hf_features = get_hf_features_from_features(m.features)
        self.arrow_schema = self.hf_features.arrow_schema
        self.last = None  # the previous episode's file indices and end frame
        if m.episodes is not None and len(m.episodes) > 0:
            e = m.episodes[-1]
            self.last = {k: int(e[k]) for k in ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
                                                "meta/episodes/file_index", "dataset_to_index")}

    def write(self, ep: int, n: int, cols: dict[str, np.ndarray], tasks: list[str] | None, default_task: str) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, INFO_PATH, STATS_PATH, flatten_dict, serialize_dict

        m = self.ds.meta
        root = Path(m.root)
        episode_tasks = list({default_task}) if tasks is None else list(set(tasks))
        m.save_episode_tasks(episode_tasks)  # writes meta/tasks.parquet when a task is new
        if tasks is None or len(episode_tasks) == 1:
            task_index = np.full(n, int(m.get_task_index(episode_tasks[0])), dtype=np.int64)
        else:
            lut = {t: int(m.get_task_index(t)) for t in episode_tasks}
            task_index = np.array([lut[t] for t in tasks], dtype=np.int64)
        start = 0 if self.last is None else self.last["dataset_to_index"]
        # The episode buffer as LeRobot holds it before writing: shape-(1,) features as (N,) columns.
        buf = {}
        for key, ft in self.features.items():
            if key == "timestamp":
                buf[key] = np.arange(n) / m.fps  # float64, as np.stack of Python floats
            elif key == "frame_index":
                buf[key] = np.arange(n, dtype=np.int64)
            elif key == "episode_index":
                buf[key] = np.full(n, ep, dtype=np.int64)
            elif key == "index":
                buf[key] = np.arange(start, start + n, dtype=np.int64)
            elif key == "task_index":
                buf[key] = task_index
            else:
                a = cols[key]
                buf[key] = a.reshape(n) if tuple(ft["shape"]) == (1,) else a
        ep_stats = episode_stats(buf, self.features)

        if self.last is None:
            d_chunk, d_file, m_chunk, m_file = 0, 0, 0, 0
        else:
            d_chunk, d_file = _next_file(self.last["data/chunk_index"], self.last["data/file_index"], m.chunks_size)
            m_chunk, m_file = _next_file(self.last["meta/episodes/chunk_index"], self.last["meta/episodes/file_index"],
                                         m.chunks_size)
        # Data file (the arrow table HF `Dataset.from_dict(..., features=hf_features)` builds).
        arrays = []
        for field in self.arrow_schema:
            a = buf[field.name]
            if pa.types.is_fixed_size_list(field.type):
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(a).reshape(-1),
                                                                         type=field.type.value_type), type=field.type))
            else:
                arrays.append(pa.array(a, type=field.type))
        table = pa.Table.from_arrays(arrays, schema=self.arrow_schema)
        path = root / m.data_path.format(chunk_index=d_chunk, file_index=d_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True) as w:
            w.write_table(table)
        # Meta-episodes file: the row `DatasetMetadata.save_episode` buffers, flushed by `_close_writer`.
        row = {"episode_index": ep, "tasks": episode_tasks, "length": n, "data/chunk_index": d_chunk,
               "data/file_index": d_file, "dataset_from_index": start, "dataset_to_index": start + n,
               **flatten_dict({"stats": ep_stats}),
               "meta/episodes/chunk_index": m_chunk, "meta/episodes/file_index": m_file}
        mtable = pa.Table.from_pydict({k: [v.tolist() if isinstance(v, np.ndarray) else v] for k, v in row.items()})
        mpath = root / DEFAULT_EPISODES_PATH.format(chunk_index=m_chunk, file_index=m_file)
        mpath.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(mpath, schema=mtable.schema, compression="snappy", use_dictionary=True) as w:
            w.write_table(mtable)
        # info.json / stats.json (`DatasetMetadata.save_episode`).
        m.info.total_episodes += 1
        m.info.total_frames += n
        m.info.total_tasks = len(m.tasks)
        m.info.splits = {"train": f"0:{m.info.total_episodes}"}
        # Same bytes as `write_info` / `write_stats`, but replaced atomically (never torn; no info backup needed).
        _atomic_write_bytes(root / INFO_PATH, _json_indent4(m.info.to_dict()).encode())
        m.stats = aggregate_stats([m.stats, ep_stats]) if m.stats is not None else ep_stats
        _atomic_write_bytes(root / STATS_PATH, _json_indent4(serialize_dict(m.stats)).encode())
        self.last = {"data/chunk_index": d_chunk, "data/file_index": d_file, "meta/episodes/chunk_index": m_chunk,
                     "meta/episodes/file_index": m_file, "dataset_to_index": start + n}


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
    _atomic_write_bytes(root / INFO_BACKUP, json.dumps(doc).encode())  # compact: the C encoder


def _json_indent4(obj) -> str:
    """`json.dumps(obj, indent=4, ensure_ascii=False)`, byte for byte, for dicts (str keys) / lists / str / int /
    float / bool / None: what LeRobot's `write_json` writes, without the pure-Python indenting encoder (~10x faster
    on stats.json's long float lists). Anything else goes to `json.dumps` itself."""
    from json.encoder import encode_basestring as enc_str

    inf = float("inf")

    def fl(o: float) -> str:
        if o != o:
            return "NaN"
        if o == inf:
            return "Infinity"
        if o == -inf:
            return "-Infinity"
        return float.__repr__(o)

    out: list[str] = []
    app = out.append

    def enc(o, level: int) -> None:
        if isinstance(o, str):
            app(enc_str(o))
        elif o is None:
            app("null")
        elif o is True:
            app("true")
        elif o is False:
            app("false")
        elif isinstance(o, int):
            app(int.__repr__(o))
        elif isinstance(o, float):
            app(fl(o))
        elif isinstance(o, (list, tuple)):
            if not o:
                app("[]")
                return
            ind = "\n" + "    " * (level + 1)
            try:
                app("[" + ind + ("," + ind).join(map(fl, o)) + "\n" + "    " * level + "]")  # all floats
                return
            except TypeError:
                pass
            app("[")
            for i, x in enumerate(o):
                app("," + ind if i else ind)
                enc(x, level + 1)
            app("\n" + "    " * level + "]")
        elif isinstance(o, dict):
            if not o:
                app("{}")
                return
            ind = "\n" + "    " * (level + 1)
            app("{")
            for i, (k, v) in enumerate(o.items()):
                if type(k) is not str:
                    raise _NotFast
                app(("," + ind if i else ind) + enc_str(k) + ": ")
                enc(v, level + 1)
            app("\n" + "    " * level + "}")
        else:
            raise _NotFast

    try:
        enc(obj, 0)
    except (_NotFast, RecursionError):
        return json.dumps(obj, indent=4, ensure_ascii=False)
    return "".join(out)


class _NotFast(Exception):
    pass




# ---------------------------------------------------------------------------------------------------------------
# The recorder
# ---------------------------------------------------------------------------------------------------------------


class DaggerRecorder:
    """Records DAgger episodes into a LeRobotDataset v3 (see the module docstring for the contracts).

    Build with `DaggerRecorder.create(...)` (new dataset) or `DaggerRecorder.open(...)` (append); use as a context
    manager or call `close()`.
    """

    def __init__(self, ds, *, task: str, background: bool, queue_size: int, direct_writer: bool | None = None):
        self._ds = ds
        self.root = Path(ds.root)
        self.repo_id = ds.repo_id
        self.fps = int(ds.meta.fps)
        self.features = {k: v for k, v in ds.meta.features.items() if k not in _LEROBOT_DEFAULT}
        self.task = task
        self._buf = _EpisodeBuffer(FrameValidator(self.features))
        numeric = not any(f["dtype"] in ("image", "video") for f in self.features.values())
        if direct_writer and not numeric:
            raise ValueError("direct_writer=True needs a dataset without image / video features")
        self._direct = _DirectWriter(ds) if (numeric if direct_writer is None else direct_writer) else None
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
        direct_writer: bool | None = None,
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
            direct_writer: write episodes with the recorder's own parquet writer (same files and values as LeRobot's
                `save_episode`, ~20x faster) instead of LeRobot's; None = whenever there are no image / video features
                (the only case it supports).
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
        return cls(ds, task=task, background=background, queue_size=queue_size, direct_writer=direct_writer)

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
        direct_writer: bool | None = None,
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
        return cls(ds, task=task, background=background, queue_size=queue_size, direct_writer=direct_writer)

    # -- frames ------------------------------------------------------------------------------------------------

    def add_frame(self, frame: dict) -> None:
        """Validate and buffer one frame (observation keys, `action`, DAgger keys; optional `task`, `dagger_round`).

        Raises `FrameValidationError` (naming the key) without buffering the frame.
        """
        self._check_open()
        self._buf.add(frame)

    @property
    def num_buffered_frames(self) -> int:
        """Frames of the current (unsaved) episode."""
        return self._buf.n

    def discard_episode(self) -> None:
        """Drop the buffered frames of the current episode (nothing of it was written)."""
        self._buf.reset()

    def save_episode(self, meta: EpisodeMeta | None = None, *, wait: bool = False) -> int:
        """Queue the buffered episode for writing and return its episode index.

        Durable when it returns if `wait=True` or the recorder is synchronous (`background=False`), otherwise when
        `flush()` / `close()` returns. Counts in `meta` are derived from the frames (`episode_counts`); a count given
        that differs raises `ValueError`. `dagger_round` frames are filled from `meta.round` (or must equal it).
        """
        self._check_open()
        if not self._buf.n:
            raise RecorderStateError("save_episode() with no buffered frames")
        meta = dataclasses.replace(meta or EpisodeMeta())
        taken = self._buf.take()
        n, cols, images, tasks, rounds = taken
        try:
            counts = episode_counts(cols[schema.INTERVENTION], cols[schema.CONTROL_SOURCE], cols[schema.EXPERT_LABELED])
            for k, v in counts.items():
                given = getattr(meta, k)
                if given is not None and int(given) != v:
                    raise ValueError(f"EpisodeMeta.{k}={given} but the frames give {v}; leave it None to derive it")
                setattr(meta, k, v)
            for i, r in sorted(rounds.items()):
                if r != int(meta.round):
                    raise ValueError(f"frame {i}: dagger_round={r} but EpisodeMeta.round={meta.round}")
        except ValueError:
            self._buf.restore(*taken)  # keep the episode: the caller may fix the meta and retry
            raise
        cols[schema.DAGGER_ROUND] = np.full((n, 1), int(meta.round), dtype=np.int64)
        task_list = [tasks.get(i, self.task) for i in range(n)] if tasks else None
        ep = self._next_episode
        self._next_episode += 1
        item = (ep, n, cols, images, task_list, meta)
        if self._background:
            self._queue.put(item)
            if wait:
                self.flush()
        else:
            self._write_episode(*item)
        return ep

    # -- writer ------------------------------------------------------------------------------------------------

    def _worker(self) -> None:
        import sys

        while True:
            item = self._queue.get()
            old_interval = sys.getswitchinterval()
            try:
                if item is None:
                    return
                if self._error is None:  # after a failure, later episodes are not written (they'd be misnumbered)
                    # While the writer holds the GIL, the loop thread waits up to the switch interval (5 ms by default)
                    # each time it comes back from GIL-free simulation code; a short interval bounds those stalls.
                    sys.setswitchinterval(min(old_interval, WRITER_SWITCH_INTERVAL))
                    self._write_episode(*item)
            except BaseException as e:  # noqa: BLE001  (re-raised in the caller's thread)
                logger.exception("Writing an episode failed")
                self._error = e
            finally:
                sys.setswitchinterval(old_interval)
                self._queue.task_done()

    def _write_episode(self, ep: int, n: int, cols: dict, images: dict, tasks: list[str] | None,
                       meta: EpisodeMeta) -> None:
        ds = self._ds
        if ds.meta.total_episodes != ep:
            raise DaggerError(f"internal: writing episode {ep} but the dataset has {ds.meta.total_episodes}")
        if self._direct is not None:
            self._direct.write(ep, n, cols, tasks, self.task)  # info.json written atomically: no backup needed
        else:  # image / video features: LeRobot's own writer (PNG staging, video encoding)
            for i in range(n):
                f = {k: a[i] for k, a in cols.items()}
                for k, frames in images.items():
                    f[k] = frames[i]
                f["task"] = tasks[i] if tasks is not None else self.task
                ds.add_frame(f)
            ds.save_episode()
            _rotate_files(ds)
            _write_info_backup(self.root, self.repo_id)  # LeRobot writes info.json in place
        names = {self.task} if tasks is None else set(tasks)
        row = sidecar_row(ep, n, names.pop() if len(names) == 1 else json.dumps(sorted(names)), meta)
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
        if self._buf.n:
            logger.warning("close(): discarding %d frames of an unsaved episode", self._buf.n)
            self._buf.reset()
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
