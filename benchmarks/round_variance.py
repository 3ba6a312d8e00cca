"""How much of one round's success is training noise, and how much its training view: retrain a loop round.

What it does: for one round R >= 1 of a finished `lerobot-dagger run` (its dataset, config and checkpoints),
trains round R again as the loop does (`loop.round_training`: under `train.mode=finetune` rounds 0..R from round
R-1's weights for `train.round_steps`, under `retrain` from scratch) once per training seed and training-view mode
given, and evaluates each checkpoint on `--eval-episodes` held-out seeds (`eval_seeds(run seed, N)`, Wilson 95%
intervals). The run's own round R is the
(seed = run seed, its view) cell. Rows go to `<out>/round_variance.jsonl` (rows already there are reused) and a
table is printed.

Usage:
    MUJOCO_GL=egl python benchmarks/round_variance.py --run outputs/compare/hg_dagger --round 2 \\
        --seeds 0 1 2 --views weighted labels --eval-episodes 200 --out outputs/round_variance
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a finished loop run folder (config.json, progress)")
    parser.add_argument("--round", type=int, required=True, help="the round to retrain (>= 1)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--views", nargs="+", default=["weighted", "labels"], choices=["all", "labels", "weighted"],
                        help="training-view modes (`TrainingViewConfig.mode`)")
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--out", type=Path, default=Path("outputs/round_variance"))
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()

    import torch

    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.errors import ConfigError
    from lerobot_dagger.evaluate import evaluate
    from lerobot_dagger.loop import load_config, read_progress, round_training
    from lerobot_dagger.training import train_policy

    torch.set_num_threads(args.threads)
    if not (args.run / "config.json").is_file():
        raise ConfigError(f"--run={args.run} is invalid; expected a loop run folder (config.json, progress.json)")
    cfg = load_config(args.run / "config.json")
    checkpoints = read_progress(args.run)["checkpoints"]
    if args.round < 1 or str(args.round - 1) not in checkpoints:
        raise ConfigError(f"--round={args.round} is invalid; expected a round >= 1 whose previous round is complete "
                          f"in {args.run} (complete: {sorted(checkpoints)})")
    if cfg.train.mode == "residual":
        raise ConfigError("the run trains residual heads (train.mode='residual'), whose view is fixed "
                          "('all_weighted'); this script compares views of 'finetune' / 'retrain' rounds")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "round_variance.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []

    def key(row):
        return row["run"], row["round"], row["seed"], row["view"]

    done = {key(r) for r in rows}
    for view in args.views:
        for seed in args.seeds:
            if (str(args.run), args.round, seed, view) in done:
                continue
            variant = dataclasses.replace(cfg, train=cfg.train.with_view(mode=view))
            train_dir = args.out / f"{args.run.name}_r{args.round}_{view}_s{seed}"
            if train_dir.exists():  # an unfinished training (killed): start it again
                shutil.rmtree(train_dir)
            t0 = time.perf_counter()
            result = train_policy(args.run / "dataset", output_dir=train_dir, seed=seed,
                                  repo_id=f"local/{args.run.name}",
                                  **round_training(variant, args.round, checkpoints[str(args.round - 1)], None))
            train_seconds = time.perf_counter() - t0
            ev = evaluate(str(result.checkpoint_dir), cfg.scene, EvalSettings(episodes=args.eval_episodes),
                          seed=cfg.seed, progress=False)
            row = {"run": str(args.run), "round": args.round, "seed": seed, "view": view, **ev.as_dict(),
                   "train_seconds": round(train_seconds), "checkpoint": str(result.checkpoint_dir)}
            rows.append(row)
            with path.open("a") as f:
                f.write(json.dumps(row) + "\n")
    print(f"run {args.run}, round {args.round} retrained (train.mode={cfg.train.mode}), "
          f"success on eval_seeds({cfg.seed}, {args.eval_episodes}), Wilson 95%:")
    print(f"{'view':<10}{'seed':>6}{'success':>10}{'95% CI':>16}{'train s':>9}")
    for r in sorted((r for r in rows if r["round"] == args.round and r["run"] == str(args.run)),
                    key=lambda r: (r["view"], r["seed"])):
        ci = f"[{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}]"
        print(f"{r['view']:<10}{r['seed']:>6}{r['success_rate']:>10.3f}{ci:>16}{r['train_seconds'] or '-':>9}")


if __name__ == "__main__":
    from lerobot_dagger.errors import ConfigError

    try:
        main()
    except ConfigError as e:  # bad arguments: one line, nothing written
        raise SystemExit(f"round_variance.py: error: {e}") from None
