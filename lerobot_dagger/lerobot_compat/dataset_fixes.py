"""Repairs of what LeRobot 0.6.1's dataset edit tools (`aggregate_datasets`, `delete_episodes`) leave behind.

* `fix_meta_episode_pointers`: `aggregate_datasets` keeps stale `meta/episodes/{chunk,file}_index` values when a
  source has several meta-episodes files (any resumed or recorder dataset); `delete_episodes` /
  `split_dataset` then fail on the result.
* `restore_nans`: those tools round-trip frames through pandas, which stores NaN as null; LeRobot's loader then
  fails on `None`. NaN is a legitimate value of `gate_score` / `policy_action` / `expert_action` ("absent") and
  LeRobot never writes nulls for numeric features itself, so every null there is a former NaN.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from lerobot_dagger.provenance import atomic_write_parquet


def fix_meta_episode_pointers(root: Path) -> None:
    """Make `meta/episodes/{chunk,file}_index` of every episode row point at the file that holds the row."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    for p in sorted((root / "meta/episodes").rglob("*.parquet")):
        chunk, file = (int(x) for x in re.findall(r"\d+", str(p.relative_to(root / "meta/episodes")))[-2:])
        t = pq.read_table(p)
        cols = {"meta/episodes/chunk_index": chunk, "meta/episodes/file_index": file}
        if all(pa.compute.all(pa.compute.equal(t[c], v)).as_py() for c, v in cols.items()):
            continue
        for c, v in cols.items():
            t = t.set_column(t.schema.get_field_index(c), c, pa.array([v] * len(t), pa.int64()))
        atomic_write_parquet(p, t)


def restore_nans(root: str | Path) -> int:
    """Turn nulls in float columns of the data files back into NaN; returns the number of files rewritten."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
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
            elif (pa.types.is_fixed_size_list(f.type) or pa.types.is_list(f.type)) and pa.types.is_floating(
                f.type.value_type
            ):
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
            atomic_write_parquet(p, t.cast(schema_))
            n += 1
    return n
