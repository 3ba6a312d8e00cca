"""Per-episode / per-round provenance of lerobot-dagger datasets, round selection, aggregation and import.

The per-episode table lives in the sidecar `meta/dagger_episodes.parquet` (LeRobot 0.6.1 has no API for extra
per-episode columns; its readers ignore unknown files in `meta/`). Every lerobot-dagger write path (recorder,
`aggregate`, `import_rollout_dataset`) keeps it consistent with `meta/episodes`. `read_episode_table(root)` returns
it in one call; on a dataset without a (consistent) sidecar, e.g. one edited by LeRobot's own tools, it derives the
table from the per-frame columns instead (round and counts survive; strategy / checkpoint / seed / success are lost)
and warns.

CLI: `lerobot-dagger info DATASET [--json]` prints the per-round table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from lerobot_dagger import schema
from lerobot_dagger.recorder import (
    COUNT_FIELDS,
    SIDECAR,
    SIDECAR_COLUMNS,
    episode_counts,
    read_sidecar_rows,
    sidecar_frame,
)

logger = logging.getLogger(__name__)

_CKPT_HASH_CACHE: dict[tuple[str, int, int], str] = {}


def checkpoint_hash(path: str | Path) -> str:
    """Content hash "sha256:<hex>" of a policy checkpoint's weights.

    `path` may be the `model.safetensors` file, a `pretrained_model/` directory, or a LeRobot checkpoint directory
    (`.../checkpoints/005000`, holding `pretrained_model/`). Cached per (file, size, mtime), so calling it once per
    episode costs one `stat`.
    """
    from lerobot_dagger.errors import CheckpointNotFoundError

    p = Path(path)
    for cand in (p, p / "model.safetensors", p / "pretrained_model" / "model.safetensors"):
        if cand.is_file():
            break
    else:
        raise CheckpointNotFoundError(f"no model.safetensors at or under {p}")
    st = cand.stat()
    key = (str(cand.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _CKPT_HASH_CACHE:
        h = hashlib.sha256()
        with open(cand, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _CKPT_HASH_CACHE[key] = "sha256:" + h.hexdigest()
    return _CKPT_HASH_CACHE[key]


# ---------------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------------


def _lerobot_episodes(root: Path) -> pd.DataFrame:
    """episode_index, length, tasks of `meta/episodes` (all files; stats columns not read)."""
    files = sorted((root / "meta/episodes").rglob("*.parquet"))
    if not files:
        return pd.DataFrame({"episode_index": pd.Series(dtype="int64"), "length": pd.Series(dtype="int64"), "tasks": []})
    df = pd.concat([pd.read_parquet(p, columns=["episode_index", "length", "tasks"]) for p in files])
    return df.sort_values("episode_index").reset_index(drop=True)


def derive_episode_table(root: str | Path, *, source: str = "derived", dagger_round: int | None = None) -> pd.DataFrame:
    """Build the per-episode table from the per-frame columns (for datasets without a sidecar).

    Rounds come from `dagger_round` (or `dagger_round` argument, default 0, when the column is absent); counts
    from `intervention` / `control_source` / `expert_labeled`, with the plain-demo backfill semantics where a column
    is absent (no interventions, expert in control, every action an expert label). Unknown fields are None.
    """
    root = Path(root)
    eps = _lerobot_episodes(root)
    info = json.loads((root / "meta/info.json").read_text())
    feats = info["features"]
    cols = ["episode_index"] + [c for c in (schema.DAGGER_ROUND, schema.INTERVENTION, schema.CONTROL_SOURCE, schema.EXPERT_LABELED) if c in feats]
    frames = pd.concat([pd.read_parquet(p, columns=cols) for p in sorted((root / "data").rglob("*.parquet"))]) if len(eps) else pd.DataFrame(columns=cols)
    rows = []
    for ep, g in frames.groupby("episode_index", sort=True):
        n = len(g)
        iv = g[schema.INTERVENTION].to_numpy(bool) if schema.INTERVENTION in g else np.zeros(n, bool)
        cs = g[schema.CONTROL_SOURCE].to_numpy() if schema.CONTROL_SOURCE in g else np.full(n, int(schema.ControlSource.EXPERT))
        el = g[schema.EXPERT_LABELED].to_numpy(bool) if schema.EXPERT_LABELED in g else np.ones(n, bool)
        rnd = int(g[schema.DAGGER_ROUND].iloc[0]) if schema.DAGGER_ROUND in g else int(dagger_round or 0)
        if dagger_round is not None:
            rnd = int(dagger_round)
        tasks = eps.loc[eps.episode_index == ep, "tasks"]
        task = list(tasks.iloc[0]) if len(tasks) else []
        rows.append({
            "episode_index": int(ep), "dagger_round": rnd, "strategy": None, "strategy_params": "{}",
            "checkpoint_path": None, "checkpoint_hash": None, "seed": None, "success": None, "length": n,
            **episode_counts(iv, cs, el), "task": task[0] if len(task) == 1 else json.dumps(task),
            "source": source, "recorded_at": None, "extra": "{}",
        })
    return sidecar_frame(rows)


def read_episode_table(root: str | Path) -> pd.DataFrame:
    """The per-episode provenance table of a dataset, one row per episode, sorted by `episode_index`.

    Columns (`recorder.SIDECAR_COLUMNS`): episode_index, dagger_round, strategy, strategy_params (JSON str),
    checkpoint_path, checkpoint_hash, seed (Int64, nullable), success (boolean, nullable), length (frames),
    n_expert_labels, n_interventions (takeovers), n_intervention_steps, n_context_switches, expert_steps
    (frames not under policy control), task, source ("recorded", "demo:<repo_id>", "rollout:<repo_id>", ...),
    recorded_at (ISO time), extra (JSON str).
    """
    root = Path(root)
    if not (root / "meta/info.json").exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    rows = read_sidecar_rows(root)
    eps = _lerobot_episodes(root)
    if rows is not None:
        table = sidecar_frame(rows)
        if table["episode_index"].tolist() == eps["episode_index"].tolist() and table["length"].tolist() == eps["length"].tolist():
            return table
        why = f"sidecar has {len(table)} episodes, meta/episodes {len(eps)} (or lengths differ)"
    else:
        why = f"no {SIDECAR}"
    warnings.warn(f"{root}: {why}; deriving the episode table from the per-frame columns "
                  "(strategy, checkpoint, seed and success are unknown)", stacklevel=2)
    return derive_episode_table(root)


def round_table(root_or_table: str | Path | pd.DataFrame) -> pd.DataFrame:
    """Per-round summary: episodes, frames, expert_labels, interventions, intervention_steps, expert_steps,
    successes, success_rate (over episodes with known success; NaN if none), strategies (comma-separated)."""
    t = root_or_table if isinstance(root_or_table, pd.DataFrame) else read_episode_table(root_or_table)
    if t.empty:
        return pd.DataFrame(columns=["dagger_round", "episodes", "frames", "expert_labels", "interventions",
                                     "intervention_steps", "expert_steps", "successes", "success_rate", "strategies"])
    out = []
    for rnd, g in t.groupby("dagger_round", sort=True):
        known = g["success"].dropna()
        out.append({
            "dagger_round": int(rnd), "episodes": len(g), "frames": int(g["length"].sum()),
            "expert_labels": int(g["n_expert_labels"].sum()), "interventions": int(g["n_interventions"].sum()),
            "intervention_steps": int(g["n_intervention_steps"].sum()), "expert_steps": int(g["expert_steps"].sum()),
            "successes": int(known.astype(bool).sum()),
            "success_rate": float(known.astype(bool).mean()) if len(known) else float("nan"),
            "strategies": ",".join(sorted({s for s in g["strategy"].dropna()})),
        })
    return pd.DataFrame(out)


def episodes_for_rounds(root_or_table, rounds) -> list[int]:
    """Episode indices (sorted) whose `dagger_round` is in `rounds` (an iterable of ints)."""
    t = root_or_table if isinstance(root_or_table, pd.DataFrame) else read_episode_table(root_or_table)
    wanted = {int(r) for r in rounds}
    return sorted(int(e) for e in t.loc[t["dagger_round"].isin(wanted), "episode_index"])


def episodes_up_to_round(root_or_table, n: int) -> list[int]:
    """Episode indices (sorted) of rounds 0..n inclusive (the usual DAgger aggregate D_0 ∪ … ∪ D_n)."""
    t = root_or_table if isinstance(root_or_table, pd.DataFrame) else read_episode_table(root_or_table)
    return sorted(int(e) for e in t.loc[t["dagger_round"] <= int(n), "episode_index"])


def training_dataset(root: str | Path, *, rounds=None, up_to: int | None = None, repo_id: str | None = None, **kwargs):
    """A stock `LeRobotDataset` over the episodes of a round set (`rounds`) or of rounds ≤ `up_to`.

    `kwargs` go to `LeRobotDataset` (delta_timestamps, video_backend, ...). For `lerobot-train`, pass the same
    selection as `--dataset.episodes="[...]"` (see `episodes_for_rounds`).
    """
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.recorder import _repo_id_of

    if (rounds is None) == (up_to is None):
        raise ValueError("give exactly one of rounds=[...] or up_to=n")
    eps = episodes_for_rounds(root, rounds) if rounds is not None else episodes_up_to_round(root, up_to)
    if not eps:
        raise ValueError(f"{root}: no episodes in rounds {rounds if rounds is not None else f'<= {up_to}'}")
    kwargs.setdefault("video_backend", "pyav")
    return LeRobotDataset(repo_id or _repo_id_of(Path(root)), root=root, episodes=eps, **kwargs)


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger info DATASET [--json] [--episodes]`: per-round table of a dataset."""
    ap = argparse.ArgumentParser(prog="lerobot-dagger info", description="Per-round summary of a lerobot-dagger dataset")
    ap.add_argument("dataset", help="dataset root directory (the folder holding meta/info.json)")
    ap.add_argument("--json", action="store_true", help="print JSON (rounds, totals, and episodes with --episodes)")
    ap.add_argument("--episodes", action="store_true", help="also list every episode")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    root = Path(args.dataset)
    try:
        table = read_episode_table(root)
    except FileNotFoundError as e:
        print(f"lerobot-dagger info: {e}", file=sys.stderr)
        return 2
    rounds = round_table(table)
    info = json.loads((root / "meta/info.json").read_text())
    totals = {"episodes": int(len(table)), "frames": int(table["length"].sum()), "fps": info["fps"],
              "robot_type": info.get("robot_type"), "rounds": int(rounds.shape[0])}
    if args.json:
        doc = {"dataset": str(root), "totals": totals,
               "rounds": json.loads(rounds.to_json(orient="records"))}
        if args.episodes:
            doc["episodes"] = json.loads(table.to_json(orient="records"))
        print(json.dumps(doc, indent=2))
        return 0
    print(f"{root}: {totals['episodes']} episodes, {totals['frames']} frames @ {totals['fps']} fps, "
          f"robot {totals['robot_type']}")
    if rounds.empty:
        print("(no episodes)")
    else:
        show = rounds.copy()
        show["success_rate"] = show["success_rate"].map(lambda v: "-" if pd.isna(v) else f"{v:.2f}")
        print(show.to_string(index=False))
    if args.episodes:
        print(table.drop(columns=["extra", "recorded_at"]).to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())


# ---------------------------------------------------------------------------------------------------------------
# Backfill, aggregation, import
# ---------------------------------------------------------------------------------------------------------------

#: How the DAgger columns are filled for datasets that lack them.
BACKFILL_MODES = ("demo", "rollout")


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
    import os
    import shutil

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
                      target_features: dict[str, dict] | None) -> None:
    """Copy `src` to `dst`, adding missing DAgger columns (per `mode`), setting `dagger_round` (if given) and the
    feature `names` of `target_features` (names are metadata only; LeRobot's merge compares them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import load_stats, write_stats

    from lerobot_dagger.recorder import _atomic_write_bytes

    _copy_tree(src, dst)
    info = json.loads((dst / "meta/info.json").read_text())
    feats = info["features"]
    dagger = schema.dagger_features()
    new_keys = [k for k in schema.DAGGER_KEYS if k not in feats]
    if new_keys and mode is None:
        raise ValueError(f"{src} lacks the DAgger features {new_keys}; give a backfill mode ({BACKFILL_MODES})")
    for k in new_keys:
        feats[k] = {**dagger[k], "names": feats[schema.ACTION]["names"]} if dagger[k]["shape"] == dagger[schema.ACTION]["shape"] else dict(dagger[k])
    if target_features:
        for k, spec in target_features.items():
            if k in feats and k not in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
                if feats[k]["dtype"] != spec["dtype"] or tuple(feats[k]["shape"]) != tuple(spec["shape"]):
                    from lerobot_dagger.errors import DatasetMismatchError

                    raise DatasetMismatchError(
                        f"{src}: feature {k!r} is {feats[k]['dtype']} {tuple(feats[k]['shape'])}, "
                        f"the other datasets have {spec['dtype']} {tuple(spec['shape'])}")
                feats[k]["names"] = spec.get("names")
    # LeRobot's loader turns JSON shape lists into tuples, and `(1,)` selects a scalar column.
    hf_features = get_hf_features_from_features({k: {**v, "shape": tuple(v["shape"])} for k, v in feats.items()})
    recompute = set(new_keys) | ({schema.DAGGER_ROUND} if dagger_round is not None else set())
    rec_feats = {k: feats[k] for k in recompute}
    ep_stats: dict[int, dict] = {}
    for p in sorted((dst / "data").rglob("*.parquet")):
        table = pq.read_table(p)
        df = table.select([c for c in (schema.ACTION, schema.INTERVENTION, "episode_index") if c in table.column_names]).to_pandas()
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
        table = table.select([k for k in hf_features if k in table.column_names]).cast(hf_features.arrow_schema)
        out = pa.BufferOutputStream()
        pq.write_table(table, out, compression="snappy")
        _atomic_write_bytes(p, out.getvalue().to_pybytes())
    # Per-episode stats columns of the new features, then the dataset stats.
    for p in sorted((dst / "meta/episodes").rglob("*.parquet")):
        df = pd.read_parquet(p)
        for k in recompute:
            for stat in next(iter(ep_stats.values()))[k]:
                df[f"stats/{k}/{stat}"] = [np.asarray(ep_stats[int(e)][k][stat]).tolist() for e in df["episode_index"]]
        out = pa.BufferOutputStream()
        pq.write_table(pa.Table.from_pandas(df, preserve_index=False), out, compression="snappy")
        _atomic_write_bytes(p, out.getvalue().to_pybytes())
    stats = load_stats(dst) or {}
    stats.update(aggregate_stats([{k: s[k] for k in recompute} for s in ep_stats.values()]) if ep_stats else {})
    write_stats(stats, dst)
    _atomic_write_bytes(dst / "meta/info.json", json.dumps(info, indent=4).encode())


def _fix_meta_episode_pointers(root: Path) -> None:
    """Make `meta/episodes/{chunk,file}_index` of every episode row point at the file that holds the row.

    Works around LeRobot 0.6.1's `aggregate_datasets`, which keeps stale values when a source has several
    meta-episodes files (any resumed / recorder dataset); `delete_episodes` / `split_dataset` then fail.
    """
    import re

    import pyarrow as pa
    import pyarrow.parquet as pq

    from lerobot_dagger.recorder import _atomic_write_bytes

    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        chunk, file = (int(x) for x in re.findall(r"\d+", str(p.relative_to(root / "meta/episodes")))[-2:])
        t = pq.read_table(p)
        cols = {"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file}
        if all(pa.compute.all(pa.compute.equal(t[c], v)).as_py() for c, v in cols.items()):
            continue
        for c, v in cols.items():
            t = t.set_column(t.schema.get_field_index(c), c, pa.array([v] * len(t), pa.int64()))
        out = pa.BufferOutputStream()
        pq.write_table(t, out, compression="snappy")
        _atomic_write_bytes(p, out.getvalue().to_pybytes())


def restore_nans(root: str | Path) -> int:
    """Turn nulls in float columns of the data files back into NaN; returns the number of files rewritten.

    LeRobot 0.6.1's `aggregate_datasets` (and other pandas-based edit tools) round-trips frames through pandas, which
    stores NaN as null; LeRobot's loader then fails on `None` ("Could not infer dtype of NoneType"). NaN is a
    legitimate value of `gate_score` / `policy_action` / `expert_action` ("absent"); LeRobot never writes nulls for
    numeric features itself, so every null there is a former NaN.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from lerobot_dagger.recorder import _atomic_write_bytes

    from lerobot.datasets.feature_utils import get_hf_features_from_features

    info = json.loads((Path(root) / "meta/info.json").read_text())
    hf = get_hf_features_from_features({k: {**v, "shape": tuple(v["shape"])} for k, v in info["features"].items()})
    n = 0
    for p in sorted((Path(root) / "data").rglob("*.parquet")):
        t = pq.read_table(p)
        schema_ = pa.schema([hf.arrow_schema.field(c) for c in t.column_names], metadata=hf.arrow_schema.metadata)
        changed = False
        for i, f in enumerate(t.schema):
            col = t.column(i)
            if pa.types.is_floating(f.type) and col.null_count:
                t = t.set_column(i, f, pc.fill_null(col, pa.scalar(float("nan"), f.type)))
                changed = True
            elif (pa.types.is_fixed_size_list(f.type) or pa.types.is_list(f.type)) and pa.types.is_floating(f.type.value_type):
                chunks = []
                for ch in col.chunks:
                    vals = ch.values
                    if vals.null_count:
                        vals = pc.fill_null(vals, pa.scalar(float("nan"), f.type.value_type))
                        changed = True
                    if pa.types.is_fixed_size_list(f.type):
                        chunks.append(pa.FixedSizeListArray.from_arrays(vals, f.type.list_size))
                    else:
                        chunks.append(pa.ListArray.from_arrays(ch.offsets, vals))
                t = t.set_column(i, f, pa.chunked_array(chunks, f.type))
        if changed:
            t = t.cast(schema_)
            out = pa.BufferOutputStream()
            pq.write_table(t, out, compression="snappy")
            _atomic_write_bytes(p, out.getvalue().to_pybytes())
            n += 1
    return n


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
    otherwise `DatasetMismatchError` before anything is written. The LeRobot 0.6.1 meta pointer bug of
    `aggregate_datasets` is repaired, so `delete_episodes` / `split_dataset` work on the result.
    """
    import shutil
    import tempfile

    from lerobot.datasets import aggregate_datasets

    from lerobot_dagger.errors import DatasetMismatchError
    from lerobot_dagger.recorder import _repo_id_of, _write_info_backup, write_sidecar

    sources = [Path(s) for s in sources]
    out_root = Path(out_root)
    if out_root.exists():
        raise FileExistsError(f"{out_root} exists; aggregate writes a new dataset")
    if not sources:
        raise ValueError("aggregate() needs at least one source")
    rounds = list(rounds) if rounds is not None else [None] * len(sources)
    backfill = list(backfill) if backfill is not None else [None] * len(sources)
    if len(rounds) != len(sources) or len(backfill) != len(sources):
        raise ValueError("rounds / backfill must have one entry per source")
    infos = [json.loads((s / "meta/info.json").read_text()) for s in sources]
    for s, i in zip(sources[1:], infos[1:], strict=True):
        for attr in ("fps", "robot_type"):
            if i.get(attr) != infos[0].get(attr):
                raise DatasetMismatchError(f"{s}: {attr} {i.get(attr)!r}, {sources[0]} has {infos[0].get(attr)!r}")
    has_dagger = [all(k in i["features"] for k in schema.DAGGER_KEYS) for i in infos]
    ref = next((i["features"] for i, d in zip(infos, has_dagger, strict=True) if d), infos[0]["features"])
    # Check observation/action specs up front (nothing written yet).
    for s, i in zip(sources, infos, strict=True):
        a = {k: v for k, v in i["features"].items() if k not in schema.DAGGER_KEYS}
        b = {k: v for k, v in ref.items() if k not in schema.DAGGER_KEYS}
        diffs = [d for d in _shape_diffs(b, a)]
        if diffs:
            raise DatasetMismatchError(f"cannot merge {s}: " + "; ".join(diffs))

    tables = []
    with tempfile.TemporaryDirectory(dir=out_root.parent, prefix=f".{out_root.name}.stage-") as stage:
        roots, repo_ids = [], []
        for n, (s, i, d) in enumerate(zip(sources, infos, has_dagger, strict=True)):
            mode = backfill[n] or (None if d else ("rollout" if schema.INTERVENTION in i["features"] else "demo"))
            src_table = read_episode_table(s) if d and mode is None else None
            names_differ = any(i["features"].get(k, {}).get("names") != v.get("names") for k, v in ref.items() if k in i["features"])
            if mode is not None or rounds[n] is not None or names_differ:
                staged = Path(stage) / f"src{n}"
                _backfill_dataset(s, staged, mode=mode, dagger_round=(rounds[n] if rounds[n] is not None else (0 if mode else None)), target_features=ref)
                root_n = staged
            else:
                root_n = s
            t = src_table if src_table is not None else derive_episode_table(root_n)
            if src_table is not None and rounds[n] is not None:
                t = t.assign(dagger_round=int(rounds[n]))
            kind = {"demo": "demo", "rollout": "rollout", None: "dagger"}[mode]
            t = t.assign(source=[f"{kind}:{_repo_id_of(s)}/{int(e)}" for e in t["episode_index"]])
            if mode == "demo":
                t = t.assign(strategy="demo")
            elif mode == "rollout":
                t = t.assign(strategy="lerobot_rollout_dagger")
            tables.append(t)
            roots.append(root_n)
            repo_ids.append(_repo_id_of(s))
        # LeRobot keys its metadata by repo_id; make them unique for the call.
        aggregate_datasets([f"{r}_{n}" for n, r in enumerate(repo_ids)], repo_id, roots=roots, aggr_root=out_root)
    _fix_meta_episode_pointers(out_root)
    restore_nans(out_root)
    offset, rows = 0, []
    for t in tables:
        t = t.copy()
        t["episode_index"] = t["episode_index"] - t["episode_index"].min() + offset if len(t) else t["episode_index"]
        offset += len(t)
        rows += t.to_dict("records")
    write_sidecar(out_root, [{k: (None if _isna(v) else v) for k, v in r.items()} for r in rows])
    _write_info_backup(out_root, repo_id)
    return out_root


#: An alias: LeRobot calls this operation "merge".
merge = aggregate


def delete_episodes(root: str | Path, episode_indices, out_root: str | Path, *, repo_id: str | None = None) -> Path:
    """Write a copy of the dataset at `root` without `episode_indices` to `out_root` (must not exist), with LeRobot's
    `dataset_tools.delete_episodes`, and carry the per-episode table over: the kept episodes' sidecar rows,
    renumbered like LeRobot renumbers the episodes (consecutively, in order). `root` is not modified.

    `repo_id` defaults to "<source repo_id>_del". Raises `ValueError` (LeRobot's) for unknown indices, an empty list
    or deleting every episode, before anything is written.
    """
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.dataset_tools import delete_episodes as lerobot_delete_episodes

    from lerobot_dagger.recorder import _repo_id_of, _write_info_backup, write_sidecar

    root, out_root = Path(root), Path(out_root)
    if out_root.exists():
        raise FileExistsError(f"{out_root} exists; delete_episodes writes a new dataset")
    drop = sorted({int(e) for e in episode_indices})
    table = read_episode_table(root)
    src_repo = _repo_id_of(root)
    repo_id = repo_id or f"{src_repo}_del"
    ds = LeRobotDataset(src_repo, root=root, video_backend="pyav")
    lerobot_delete_episodes(ds, drop, output_dir=out_root, repo_id=repo_id)
    _fix_meta_episode_pointers(out_root)
    restore_nans(out_root)
    kept = table[~table["episode_index"].isin(drop)].sort_values("episode_index").reset_index(drop=True)
    kept["episode_index"] = np.arange(len(kept), dtype=np.int64)
    write_sidecar(out_root, [{k: (None if _isna(v) else v) for k, v in r.items()} for r in kept.to_dict("records")])
    _write_info_backup(out_root, repo_id)
    return out_root


def _isna(v) -> bool:
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


def _shape_diffs(expected: dict, actual: dict) -> list[str]:
    out = []
    for k in sorted(set(expected) | set(actual)):
        if k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            continue
        if k not in actual:
            out.append(f"feature {k!r} missing")
        elif k not in expected:
            out.append(f"extra feature {k!r}")
        elif actual[k]["dtype"] != expected[k]["dtype"] or tuple(actual[k]["shape"]) != tuple(expected[k]["shape"]):
            out.append(f"feature {k!r} is {actual[k]['dtype']} {tuple(actual[k]['shape'])}, expected "
                       f"{expected[k]['dtype']} {tuple(expected[k]['shape'])}")
    return out


def import_rollout_dataset(src: str | Path, out_root: str | Path, *, repo_id: str, dagger_round: int) -> Path:
    """Convert a dataset recorded by `lerobot-rollout --strategy.type=dagger` (per-frame `intervention` only) into a
    lerobot-dagger dataset at `out_root`: `intervention` frames become human corrections (`control_source=human`,
    `expert_labeled`, `expert_action=action`, `segment=correction`), the others policy steps
    (`policy_action=action`); every episode gets `dagger_round`. `src` is not modified."""
    info = json.loads((Path(src) / "meta/info.json").read_text())
    if schema.INTERVENTION not in info["features"]:
        raise ValueError(f"{src} has no 'intervention' feature; it is not a lerobot-rollout DAgger dataset "
                         "(use aggregate(..., backfill=['demo']) for plain demonstrations)")
    return aggregate([src], out_root, repo_id=repo_id, rounds=[dagger_round], backfill=["rollout"])
