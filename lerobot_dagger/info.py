"""`lerobot-dagger info DATASET [--json] [--episodes]`: the per-round table of a dataset (episodes, frames, expert
labels, interventions, context switches, the fraction of steps a learned gate gave the expert, success), read
through `provenance` only, so it starts fast."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from lerobot_dagger.errors import DaggerError
from lerobot_dagger.integrity import check_readable
from lerobot_dagger.provenance import read_episode_table, read_info, round_table


def main(argv: list[str] | None = None) -> int:
    """`lerobot-dagger info DATASET [--json] [--episodes]`: per-round table of a dataset."""
    ap = argparse.ArgumentParser(
        prog="lerobot-dagger info", description="Per-round summary of a lerobot-dagger dataset"
    )
    ap.add_argument("dataset", help="dataset root directory (the folder holding meta/info.json)")
    ap.add_argument("--json", action="store_true", help="print JSON (rounds, totals, and episodes with --episodes)")
    ap.add_argument("--episodes", action="store_true", help="also list every episode")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    root = Path(args.dataset)
    try:
        check_readable(root)
        table = read_episode_table(root)
    except (FileNotFoundError, DaggerError) as e:
        print(f"lerobot-dagger info: {e}", file=sys.stderr)
        return 2
    rounds = round_table(table)
    info = read_info(root)
    totals = {
        "episodes": int(len(table)),
        "frames": int(table["length"].sum()),
        "fps": info["fps"],
        "robot_type": info.get("robot_type"),
        "rounds": int(rounds.shape[0]),
    }
    if args.json:
        doc = {"dataset": str(root), "totals": totals, "rounds": json.loads(rounds.to_json(orient="records"))}
        if args.episodes:
            doc["episodes"] = json.loads(table.to_json(orient="records"))
        print(json.dumps(doc, indent=2))
        return 0
    print(
        f"{root}: {totals['episodes']} episodes, {totals['frames']} frames @ {totals['fps']} fps, "
        f"robot {totals['robot_type']}"
    )
    if rounds.empty:
        print("(no episodes)")
    else:
        show = rounds.copy()
        for col in ("success_rate", "gated_fraction"):
            show[col] = show[col].map(lambda v: "-" if pd.isna(v) else f"{v:.2f}")
        print(show.to_string(index=False))
    if args.episodes:
        print(table.drop(columns=["extra", "recorded_at"]).to_string(index=False))
    return 0
