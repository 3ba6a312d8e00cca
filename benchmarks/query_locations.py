"""Where a label-budget run's state queries landed: in which rollouts and at which frames.

For each run folder (a `lerobot-dagger run` with a query strategy: `lazy_dagger_query`, `stagger`), reads the
episode metadata (`meta/dagger_episodes.parquet`): every query episode names its source rollout and frame
(`extra.query_of`); prints, per run, the number of queries, the share whose source rollout failed, the share at
source frames < 100, 100-199 and >= 200, and the median frame. Nothing is re-run.

Usage:
    python benchmarks/query_locations.py outputs/study/runs/transfer_cube/lazy_dagger_query/seed1 \
        outputs/study/runs/transfer_cube/lazy_dagger_query_random/seed1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def query_locations(run: Path) -> dict:
    """Summary of the queries of one run folder (see the module docstring)."""
    import numpy as np
    import pandas as pd

    table = run / "dataset" / "meta" / "dagger_episodes.parquet"
    if not table.is_file():
        raise SystemExit(f"{run}: no {table.relative_to(run)}; expected a `lerobot-dagger run` folder")
    episodes = pd.read_parquet(table)
    success = dict(zip(episodes.episode_index, episodes.success, strict=True))
    sources = [json.loads(e)["query_of"] for e in episodes.extra if e and "query_of" in json.loads(e)]
    if not sources:
        raise SystemExit(f"{run}: no query episodes (extra.query_of) in its dataset; expected a query strategy's run")
    frames = np.array([s["frame_index"] for s in sources])
    failed = np.array([not bool(success[s["episode_index"]]) for s in sources])
    return {"run": str(run), "queries": len(sources), "from_failed_rollouts": float(failed.mean()),
            "frames_lt_100": float(np.mean(frames < 100)),
            "frames_100_199": float(np.mean((frames >= 100) & (frames < 200))),
            "frames_ge_200": float(np.mean(frames >= 200)), "median_frame": float(np.median(frames))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="run folders of a query strategy")
    args = ap.parse_args(argv)
    print(f"{'run':<64}{'queries':>8}{'failed src':>11}{'<100':>6}{'100-199':>8}{'>=200':>6}{'median':>7}")
    for run in args.runs:
        r = query_locations(run)
        print(f"{r['run']:<64}{r['queries']:>8}{r['from_failed_rollouts']:>11.2f}{r['frames_lt_100']:>6.2f}"
              f"{r['frames_100_199']:>8.2f}{r['frames_ge_200']:>6.2f}{r['median_frame']:>7.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
