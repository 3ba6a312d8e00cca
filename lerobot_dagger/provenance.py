"""Per-episode provenance of lerobot-dagger datasets: the episode table in `meta/` and the files beside it.

LeRobot 0.6.1 has no API for extra per-episode columns (its readers ignore unknown files in `meta/`), so the
table lives in the sidecar `meta/dagger_episodes.parquet`, one row per episode (`SIDECAR_COLUMNS`). The recorder
commits an episode by atomically replacing it; `dataset_tools` keeps it consistent when it merges or deletes.
Everything that reads the table (rounds selection, training, `info`, the rerun viewer) goes through
`read_episode_table`, which falls back to deriving it from the per-frame columns for datasets without a
consistent sidecar (e.g. edited by LeRobot's own tools).

Also here: `meta/dagger_info.json`, an atomic backup of `info.json` with the dataset's repo id (LeRobot writes
`info.json` in place), and `atomic_write_bytes`, the one way files in a dataset are replaced.
"""

from __future__ import annotations

import functools
import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import schema

SIDECAR = "meta/dagger_episodes.parquet"
INFO_BACKUP = "meta/dagger_info.json"
INFO = "meta/info.json"
#: Per-episode counts, derived from the frames by `episode_counts`.
COUNT_FIELDS = ("n_expert_labels", "n_interventions", "n_intervention_steps", "n_context_switches", "expert_steps")
#: Columns of the episode table, in order (see `read_episode_table` for their meaning).
SIDECAR_COLUMNS = [
    "episode_index", "dagger_round", "strategy", "strategy_params", "checkpoint_path", "checkpoint_hash",
    "seed", "success", "length", *COUNT_FIELDS, "expert_cost", "task", "source", "recorded_at", "extra",
]
_INT_COLUMNS = ["episode_index", "dagger_round", "length", *COUNT_FIELDS]
_STRING_COLUMNS = ["strategy", "strategy_params", "checkpoint_path", "checkpoint_hash", "task", "source",
                   "recorded_at", "extra"]


@dataclass
class EpisodeMeta:
    """Per-episode provenance, one row of the episode table.

    Attributes:
        round: DAgger round index (0 = initial demonstrations). Also written per frame as `dagger_round`.
        strategy: strategy name (e.g. "bc", "dagger", "hg_dagger").
        strategy_params: JSON-serialisable parameters (β, thresholds, ...), stored as a JSON string.
        checkpoint_path / checkpoint_hash: the learner that acted (None for pure expert demos); the hash is
            `checkpoints.checkpoint_hash(path)`.
        seed: env reset seed of the episode. success: task success (None if unknown).
        n_expert_labels, n_interventions, n_intervention_steps, n_context_switches, expert_steps: leave None; the
            recorder derives them from the frames (`episode_counts`). A value given must equal the derived one.
        expert_cost: the episode's expert effort under the run's cost model (`config.CostSettings.cost`); None
            when unknown (e.g. episodes recorded by other tools).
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
    expert_cost: float | None = None
    extra: dict = field(default_factory=dict)


def _runs(flags: np.ndarray) -> int:
    """Number of maximal runs of True in a 1-D bool array."""
    f = np.asarray(flags, dtype=bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def episode_counts(intervention: np.ndarray, control_source: np.ndarray, expert_labeled: np.ndarray) -> dict[str, int]:
    """Derive the per-episode counts from per-frame columns (pure; each array has shape (T,) or (T, 1)).

    * `n_expert_labels`: frames whose `action` is an expert label (`expert_labeled`).
    * `n_interventions`: takeovers, i.e. maximal runs of `intervention == True`.
    * `n_intervention_steps`: frames with `intervention == True`.
    * `n_context_switches`: frames where `control_source` differs from the previous frame.
    * `expert_steps`: frames where the expert, a human or the β-mix expert acted (neither the policy nor an
      imported frame, `control_source=dataset`), "expert time" in steps (÷ fps for seconds).
    """
    cs = np.asarray(control_source).reshape(-1)
    driven = (cs != int(schema.ControlSource.POLICY)) & (cs != int(schema.ControlSource.DATASET))
    return {
        "n_expert_labels": int(np.count_nonzero(np.asarray(expert_labeled, dtype=bool))),
        "n_interventions": _runs(intervention),
        "n_intervention_steps": int(np.count_nonzero(np.asarray(intervention, dtype=bool))),
        "n_context_switches": int(np.count_nonzero(cs[1:] != cs[:-1])) if cs.size > 1 else 0,
        "expert_steps": int(np.count_nonzero(driven)),
    }


def json_default(o):
    """`json.dumps(default=...)` for numpy scalars / arrays and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def sidecar_row(episode_index: int, length: int, task: str, meta: EpisodeMeta, source: str = "recorded") -> dict:
    """One episode-table row (a dict keyed by `SIDECAR_COLUMNS`) for an episode with complete counts in `meta`."""
    return {
        "episode_index": int(episode_index),
        "dagger_round": int(meta.round),
        "strategy": str(meta.strategy),
        "strategy_params": json.dumps(meta.strategy_params, sort_keys=True, default=json_default),
        "checkpoint_path": None if meta.checkpoint_path is None else str(meta.checkpoint_path),
        "checkpoint_hash": meta.checkpoint_hash,
        "seed": None if meta.seed is None else int(meta.seed),
        "success": None if meta.success is None else bool(meta.success),
        "length": int(length),
        **{k: int(getattr(meta, k)) for k in COUNT_FIELDS},
        "expert_cost": None if meta.expert_cost is None else float(meta.expert_cost),
        "task": task,
        "source": source,
        "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "extra": json.dumps(meta.extra, sort_keys=True, default=json_default),
    }


def isna(v) -> bool:
    """True for a missing table value (None, NaN, pd.NA); False for any other scalar, arrays included."""
    if v is None:
        return True
    if isinstance(v, (str, bytes, bool, int, np.ndarray, list, tuple, dict)):
        return False
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


# ---------------------------------------------------------------------------------------------------------------
# Atomic files
# ---------------------------------------------------------------------------------------------------------------


def atomic_write_bytes(path: Path, data: bytes, *, durable: bool = False) -> None:
    """Replace `path` with `data` atomically: readers see the old or the new file, never a torn one.

    `durable`: fsync the new file before the replace and its folder after, so that the replace survives a power
    loss (the sidecar's replace is the recorder's commit point).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        if durable:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_paths([path.parent])


def fsync_paths(paths) -> None:
    """fsync each file or folder of `paths` (folders make the creation / renaming of their entries durable)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_parquet(path: Path, table) -> None:
    """Replace the parquet file `path` with the arrow `table` (snappy), atomically (`atomic_write_bytes`)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = pa.BufferOutputStream()
    pq.write_table(table, out, compression="snappy")
    atomic_write_bytes(path, out.getvalue().to_pybytes())


def read_info(root: Path) -> dict:
    """`meta/info.json`, or the info held in the backup `meta/dagger_info.json` when it is missing or torn.

    Raises `FileNotFoundError` when neither is readable (not a LeRobot dataset).
    """
    root = Path(root)
    try:
        return json.loads((root / INFO).read_text())
    except (OSError, json.JSONDecodeError):
        pass
    try:
        return json.loads((root / INFO_BACKUP).read_text())["info"]
    except (OSError, json.JSONDecodeError, KeyError):
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no readable meta/info.json)") from None


def write_info_backup(root: Path, repo_id: str) -> None:
    """Atomically copy `info.json` (written non-atomically by LeRobot) to `meta/dagger_info.json`."""
    info = json.loads((Path(root) / INFO).read_text())
    doc = {"format": "lerobot-dagger", "version": 1, "repo_id": repo_id, "info": info}
    atomic_write_bytes(Path(root) / INFO_BACKUP, json.dumps(doc).encode())


def repo_id_of(root: Path) -> str:
    """The dataset's repo id: LeRobot needs one even for local datasets; the info backup keeps it."""
    root = Path(root)
    try:
        return json.loads((root / INFO_BACKUP).read_text()).get("repo_id") or f"local/{root.name}"
    except (OSError, json.JSONDecodeError):
        return f"local/{root.name}"


# ---------------------------------------------------------------------------------------------------------------
# The sidecar
# ---------------------------------------------------------------------------------------------------------------


def sidecar_frame(rows: list[dict]) -> pd.DataFrame:
    """Rows → a DataFrame with the table's column order and nullable dtypes, sorted by episode."""
    df = pd.DataFrame(rows, columns=SIDECAR_COLUMNS)
    df[_INT_COLUMNS] = df[_INT_COLUMNS].astype("int64")
    df["seed"] = df["seed"].astype("Int64")
    df["success"] = df["success"].astype("boolean")
    df["expert_cost"] = df["expert_cost"].astype("float64")
    for c in _STRING_COLUMNS:
        df[c] = df[c].astype("string")
    return df.sort_values("episode_index").reset_index(drop=True)


@functools.cache
def _sidecar_schema():
    """The arrow schema (with pandas metadata) pandas gives `sidecar_frame(...)` and a converter per column."""
    import pyarrow as pa

    arrow_schema = pa.Schema.from_pandas(sidecar_frame([]), preserve_index=False)
    conv = {f.name: (int if pa.types.is_integer(f.type) else bool if pa.types.is_boolean(f.type)
                     else float if pa.types.is_floating(f.type) else str) for f in arrow_schema}
    return arrow_schema, conv


def write_sidecar(root: Path, rows: list[dict], *, durable: bool = False) -> None:
    """Atomically (re)write `meta/dagger_episodes.parquet` from rows (dicts keyed by `SIDECAR_COLUMNS`).

    The file is what `sidecar_frame(rows).to_parquet(index=False)` writes (same arrow schema, pandas metadata and
    values), built with pyarrow directly (~10x faster than through pandas).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrow_schema, conv = _sidecar_schema()
    rows = sorted(rows, key=lambda r: int(r["episode_index"]))
    cols = {c: [None if isna(v := r.get(c)) else f(v) for r in rows] for c, f in conv.items()}
    out = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pydict(cols, schema=arrow_schema), out)
    (Path(root) / "meta").mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(root) / SIDECAR, out.getvalue().to_pybytes(), durable=durable)


def read_sidecar_rows(root: Path) -> list[dict] | None:
    """The sidecar rows as dicts (missing values None), or None if the dataset has no sidecar."""
    p = Path(root) / SIDECAR
    if not p.exists():
        return None
    df = pd.read_parquet(p)
    return df.astype(object).where(df.notna(), None).to_dict("records")


def table_rows(table: pd.DataFrame) -> list[dict]:
    """An episode table → rows for `write_sidecar` (missing values None)."""
    return [{k: (None if isna(v) else v) for k, v in r.items()} for r in table.to_dict("records")]


# ---------------------------------------------------------------------------------------------------------------
# Reading the table
# ---------------------------------------------------------------------------------------------------------------


def lerobot_episodes(root: Path) -> pd.DataFrame:
    """episode_index, length, tasks of LeRobot's `meta/episodes` files (stats columns not read)."""
    files = sorted((Path(root) / "meta/episodes").rglob("*.parquet"))
    if not files:
        empty = pd.Series(dtype="int64")
        return pd.DataFrame({"episode_index": empty, "length": empty.copy(), "tasks": []})
    df = pd.concat([pd.read_parquet(p, columns=["episode_index", "length", "tasks"]) for p in files])
    return df.sort_values("episode_index").reset_index(drop=True)


def lerobot_tasks(root: Path) -> list[str]:
    """The task strings of LeRobot's `meta/tasks.parquet` (its index), empty when there is none."""
    path = Path(root) / "meta/tasks.parquet"
    return [str(t) for t in pd.read_parquet(path).index] if path.exists() else []


def derive_episode_table(root: str | Path, *, source: str = "derived", dagger_round: int | None = None) -> pd.DataFrame:
    """Build the episode table from the per-frame columns (for datasets without a sidecar).

    Rounds come from `dagger_round` (or the `dagger_round` argument, default 0, when the column is absent);
    counts from `intervention` / `control_source` / `expert_labeled`, with the plain-demo semantics where a column
    is absent (no interventions, expert in control, every action an expert label). Unknown fields are None.
    """
    root = Path(root)
    eps = lerobot_episodes(root)
    feats = read_info(root)["features"]
    flag_cols = (schema.DAGGER_ROUND, schema.INTERVENTION, schema.CONTROL_SOURCE, schema.EXPERT_LABELED)
    cols = ["episode_index"] + [c for c in flag_cols if c in feats]
    files = sorted((root / "data").rglob("*.parquet"))
    frames = pd.concat([pd.read_parquet(p, columns=cols) for p in files]) if len(eps) else pd.DataFrame(columns=cols)
    tasks = dict(zip(eps["episode_index"], eps["tasks"], strict=True))
    rows = []
    for ep, g in frames.groupby("episode_index", sort=True):
        n = len(g)
        iv = g[schema.INTERVENTION].to_numpy(bool) if schema.INTERVENTION in g else np.zeros(n, bool)
        cs = (
            g[schema.CONTROL_SOURCE].to_numpy()
            if schema.CONTROL_SOURCE in g
            else np.full(n, int(schema.ControlSource.EXPERT))
        )
        el = g[schema.EXPERT_LABELED].to_numpy(bool) if schema.EXPERT_LABELED in g else np.ones(n, bool)
        if dagger_round is not None:
            rnd = int(dagger_round)
        else:
            rnd = int(g[schema.DAGGER_ROUND].iloc[0]) if schema.DAGGER_ROUND in g else 0
        task = list(tasks.get(ep, []))
        rows.append(
            {
                "episode_index": int(ep),
                "dagger_round": rnd,
                "strategy": None,
                "strategy_params": "{}",
                "checkpoint_path": None,
                "checkpoint_hash": None,
                "seed": None,
                "success": None,
                "length": n,
                **episode_counts(iv, cs, el),
                "expert_cost": None,
                "task": task[0] if len(task) == 1 else json.dumps(task),
                "source": source,
                "recorded_at": None,
                "extra": "{}",
            }
        )
    return sidecar_frame(rows)


def read_episode_table(root: str | Path) -> pd.DataFrame:
    """The per-episode provenance table of a dataset, one row per episode, sorted by `episode_index`.

    Columns (`SIDECAR_COLUMNS`): episode_index, dagger_round, strategy, strategy_params (JSON str),
    checkpoint_path, checkpoint_hash, seed (Int64, nullable), success (boolean, nullable), length (frames),
    n_expert_labels, n_interventions (takeovers), n_intervention_steps, n_context_switches, expert_steps
    (frames not under policy control), expert_cost (float, NaN when unknown), task, source ("recorded",
    "demo:<repo_id>/<ep>", "rollout:...", ...),
    recorded_at (ISO time), extra (JSON str).

    Without a sidecar consistent with `meta/episodes` (same episodes, same lengths), the table is derived from the
    per-frame columns (`derive_episode_table`: strategy, checkpoint, seed and success unknown), with a warning.
    Raises `FileNotFoundError` when `root` is not a LeRobot dataset.
    """
    root = Path(root)
    if not (root / INFO).exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    rows = read_sidecar_rows(root)
    eps = lerobot_episodes(root)
    if rows is not None:
        table = sidecar_frame(rows)
        if (
            table["episode_index"].tolist() == eps["episode_index"].tolist()
            and table["length"].tolist() == eps["length"].tolist()
        ):
            return table
        why = f"sidecar has {len(table)} episodes, meta/episodes {len(eps)} (or lengths differ)"
    else:
        why = f"no {SIDECAR}"
    warnings.warn(
        f"{root}: {why}; deriving the episode table from the per-frame columns "
        "(strategy, checkpoint, seed and success are unknown)",
        stacklevel=2,
    )
    return derive_episode_table(root)


def _table(root_or_table: str | Path | pd.DataFrame) -> pd.DataFrame:
    return root_or_table if isinstance(root_or_table, pd.DataFrame) else read_episode_table(root_or_table)


ROUND_COLUMNS = [
    "dagger_round",
    "episodes",
    "frames",
    "expert_labels",
    "expert_cost",
    "interventions",
    "intervention_steps",
    "expert_steps",
    "context_switches",
    "gated_fraction",
    "successes",
    "success_rate",
    "strategies",
]


def _gated_fraction(extras: pd.Series) -> float:
    """Steps a learned gate gave the expert / steps, over a round's episodes with gate counters (NaN: none)."""
    stats = [json.loads(e or "{}").get("gate_stats") for e in extras]
    stats = [s for s in stats if s]
    steps = sum(s.get("steps", 0) for s in stats)
    return sum(s.get("steps_gated", 0) for s in stats) / steps if steps else float("nan")


def round_table(root_or_table: str | Path | pd.DataFrame) -> pd.DataFrame:
    """Per-round summary (`ROUND_COLUMNS`): episodes, frames, expert_labels, expert_cost (NaN when no episode has
    one), interventions, intervention_steps,
    expert_steps, context_switches, gated_fraction (steps a gated strategy's learned gate gave the expert, NaN for
    strategies without one), successes, success_rate (over episodes with known success; NaN if none),
    strategies."""
    t = _table(root_or_table)
    out = []
    for rnd, g in t.groupby("dagger_round", sort=True):
        known = g["success"].dropna().astype(bool)
        out.append(
            {
                "dagger_round": int(rnd),
                "episodes": len(g),
                "frames": int(g["length"].sum()),
                "expert_labels": int(g["n_expert_labels"].sum()),
                "expert_cost": float(g["expert_cost"].sum(min_count=1)),
                "interventions": int(g["n_interventions"].sum()),
                "intervention_steps": int(g["n_intervention_steps"].sum()),
                "expert_steps": int(g["expert_steps"].sum()),
                "context_switches": int(g["n_context_switches"].sum()),
                "gated_fraction": _gated_fraction(g["extra"]),
                "successes": int(known.sum()),
                "success_rate": float(known.mean()) if len(known) else float("nan"),
                "strategies": ",".join(sorted(set(g["strategy"].dropna()))),
            }
        )
    return pd.DataFrame(out, columns=ROUND_COLUMNS)


def episodes_for_rounds(root_or_table, rounds) -> list[int]:
    """Episode indices (sorted) whose `dagger_round` is in `rounds` (an iterable of ints)."""
    t = _table(root_or_table)
    wanted = {int(r) for r in rounds}
    return sorted(int(e) for e in t.loc[t["dagger_round"].isin(wanted), "episode_index"])


def episodes_up_to_round(root_or_table, n: int) -> list[int]:
    """Episode indices (sorted) of rounds 0..n inclusive (the usual DAgger aggregate D_0 ∪ … ∪ D_n)."""
    t = _table(root_or_table)
    return sorted(int(e) for e in t.loc[t["dagger_round"] <= int(n), "episode_index"])
