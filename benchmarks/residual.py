"""Residual head vs retraining vs fine-tuning on the same corrections (CR-DAgger's comparison), on one preset.

What it does (nothing else):
  1. a weak base: the preset's policy on `--demos` expert demonstrations (round 0 of `lerobot-dagger run`);
  2. one round of `--episodes` corrective episodes collected with that base under the preset's strategy (round 1);
  3. the same dataset trained three ways (`--train.mode`), each a loop run in `<out>/<mode>`:
       finetune  rounds 0..1 from the base's weights (`train.round_steps`),
       retrain   rounds 0..1 from scratch (`train.steps`),
       residual  a head on the frozen base, trained on round 1 (`train.round_steps`, the head's own presets);
     the finetune run collects round 1, the other two start from a copy of its dataset and round 0, so all three
     see exactly the same episodes;
  4. evaluates on `--eval-episodes` held-out seeds (`eval_seeds(seed, N)`, Wilson 95% intervals): the base, the
     base re-planning every `residual.n_action_steps` steps (the composite's rate, so a gain from re-planning alone
     shows), and the three arms;
  5. measures the residual's inference overhead: p50 ms of a composite chunk (base + head) against the base's
     own chunk on the same observations, the two called alternately (`--overhead-calls` observations, 3 passes,
     1 torch thread).

Writes `<out>/residual_<N>.jsonl` (one row per policy; rows already there are reused) and `<out>/residual_<N>.png`.

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/residual.py --config_path configs/transfer_cube_cpu.yaml \
        --demos 10 --episodes 50 --eval-episodes 200 --eval-envs 2 --out outputs/residual_tc [--overrides=--seed=1]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

ARMS = ("finetune", "retrain", "residual")


def fork(source: Path, target: Path) -> None:
    """`target` as a copy of the finished run `source` cut back to round 0 (its dataset keeps round 1's episodes,
    which the resumed loop then reuses instead of collecting again)."""
    if (target / "progress.json").exists():
        return
    target.mkdir(parents=True, exist_ok=True)
    shutil.copytree(source / "dataset", target / "dataset", symlinks=True)
    shutil.copytree(source / "train" / "round_00", target / "train" / "round_00", symlinks=True)
    progress = json.loads((source / "progress.json").read_text())
    base = progress["checkpoints"]["0"].replace(str(source.resolve()), str(target.resolve()))
    row = json.loads((source / "metrics.jsonl").read_text().splitlines()[0])
    (target / "metrics.jsonl").write_text(json.dumps(row | {"run": target.name, "checkpoint": base}) + "\n")
    (target / "progress.json").write_text(json.dumps({"completed_rounds": [0], "checkpoints": {"0": base},
                                                      "gates": {}}))


def replanning_copy(checkpoint: str, n_action_steps: int, path: Path) -> str:
    """A copy of `checkpoint` that executes `n_action_steps` of each chunk (the composite's re-planning rate)."""
    if not path.exists():
        shutil.copytree(checkpoint, path)
        config = json.loads((path / "config.json").read_text())
        (path / "config.json").write_text(json.dumps(config | {"n_action_steps": n_action_steps}, indent=2))
    return str(path)


def overhead(base: str, residual: str, dataset: Path, calls: int, passes: int = 3) -> dict:
    """The residual's inference cost per chunk against its base's, on `calls` observations of `dataset`: p50 wall ms
    of one chunk prediction (`PolicyRunner.first_actions`: preprocess, the whole chunk, postprocess), the two
    policies called alternately on each observation (side by side, so drifts of the machine's speed cancel in the
    ratio), `passes` times over the observations."""
    import numpy as np
    import pandas as pd

    from lerobot_dagger.policy_runner import PolicyRunner

    runners = {"base": PolicyRunner(base), "residual": PolicyRunner(residual)}
    data = pd.concat(pd.read_parquet(p) for p in sorted((dataset / "data").rglob("*.parquet")))
    keys = [k for k in runners["base"].input_keys if k in data.columns]
    rows = data.sample(n=min(calls, len(data)), random_state=0)
    frames = [{k: np.array(r[k], dtype=np.float32)[None] for k in keys} for _, r in rows.iterrows()]
    times = {name: [] for name in runners}
    for i in range(10 + passes * len(frames)):  # the first 10 calls warm up
        for name, runner in runners.items():
            t0 = time.perf_counter()
            runner.first_actions(frames[i % len(frames)])
            if i >= 10:
                times[name].append((time.perf_counter() - t0) * 1e3)
    ms = {name: statistics.median(t) for name, t in times.items()}
    return {"base_chunk_ms": round(ms["base"], 3), "residual_chunk_ms": round(ms["residual"], 3),
            "overhead_fraction": round(ms["residual"] / ms["base"] - 1.0, 4), "calls": len(times["base"])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config_path", type=Path, required=True)
    ap.add_argument("--demos", type=int, default=10, help="demonstrations of the weak base")
    ap.add_argument("--episodes", type=int, default=50, help="corrective episodes of the one round")
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--eval-envs", type=int, default=1)
    ap.add_argument("--overhead-calls", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("outputs/residual"))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--overrides", action="append", default=[], help="one draccus override of the preset per use")
    args = ap.parse_args(argv)

    import torch

    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.evaluate import evaluate
    from lerobot_dagger.loop import load_config, read_progress, run

    torch.set_num_threads(args.threads)
    cfgs, t_arm = {}, {}
    for arm in ARMS:
        out = args.out / arm
        if arm != "finetune":
            fork(args.out / "finetune", out)
        cfg = load_config(args.config_path, [f"--output_dir={out}", f"--initial_demos={args.demos}", "--rounds=1",
                                             f"--episodes_per_round={args.episodes}", f"--train.mode={arm}",
                                             *args.overrides])
        cfg.resume = out.exists()
        t0 = time.perf_counter()
        run(cfg)
        cfgs[arm], t_arm[arm] = cfg, time.perf_counter() - t0
    cfg = cfgs["finetune"]
    base = read_progress(args.out / "finetune")["checkpoints"]["0"]
    residual_ckpt = read_progress(args.out / "residual")["checkpoints"]["1"]
    rate = cfgs["residual"].train.residual.n_action_steps
    policies = {"base": base, f"base, re-planning every {rate}": replanning_copy(base, rate, args.out / "base_replan")}
    policies |= {arm: read_progress(args.out / arm)["checkpoints"]["1"] for arm in ARMS}

    path = args.out / f"residual_{args.eval_episodes}.jsonl"
    done = {r["policy"]: r for r in map(json.loads, path.read_text().splitlines())} if path.exists() else {}
    rows = []
    for name, checkpoint in policies.items():
        row = done.get(name)
        if row is None or row["checkpoint"] != checkpoint:
            ev = evaluate(checkpoint, cfg.scene, EvalSettings(episodes=args.eval_episodes, num_envs=args.eval_envs),
                          seed=cfg.seed, progress=False)
            metrics = {} if name.startswith("base") else json.loads(
                (args.out / name / "metrics.jsonl").read_text().splitlines()[1])
            row = {"policy": name, "checkpoint": checkpoint, **ev.as_dict(),
                   "expert_labels": metrics.get("cumulative_expert_labels"),
                   "train_seconds": metrics.get("train_seconds"), "train_steps": metrics.get("train_steps")}
        rows.append(row)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    cost = overhead(base, residual_ckpt, args.out / "residual" / "dataset", args.overhead_calls)

    print(f"preset {args.config_path} overrides {args.overrides}; base on {args.demos} demos, one round of "
          f"{args.episodes} {cfg.strategy.type} episodes; torch threads {args.threads}; success on "
          f"eval_seeds({cfg.seed}, {args.eval_episodes}), Wilson 95% intervals")
    print(f"{'policy':<28}{'success':>9}{'95% CI':>16}{'labels':>9}{'train s':>9}{'steps':>7}")
    for r in rows:
        ci = f"[{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}]"
        print(f"{r['policy']:<28}{r['success_rate']:>9.2f}{ci:>16}{r['expert_labels'] or '-':>9}"
              f"{r['train_seconds'] or '-':>9}{r['train_steps'] or '-':>7}")
    print("run wall s (collection, training, the loop's own evaluation): "
          + ", ".join(f"{a} {t_arm[a]:.0f}" for a in ARMS))
    print(f"inference per chunk (p50 of {args.overhead_calls}): base {cost['base_chunk_ms']:.2f} ms, composite "
          f"{cost['residual_chunk_ms']:.2f} ms: overhead {100 * cost['overhead_fraction']:.1f}%")
    (args.out / "overhead.json").write_text(json.dumps(cost, indent=2))
    print(f"results: {path}; plot: {plot(rows, path.with_suffix('.png'), args)}")
    return 0


def plot(rows: list[dict], png: Path, args) -> Path:
    """Success with its Wilson interval per policy, as a bar chart."""
    return success_bars([r["policy"] for r in rows], rows, png, ["#999", "#bbb", "#4c72b0", "#dd8452", "#55a868"],
                        f"success ({args.eval_episodes} held-out seeds)",
                        f"{args.config_path.name}: {args.demos} demos + {args.episodes} corrective episodes")


def success_bars(names: list[str], rows: list[dict], png: Path, colors: list[str], ylabel: str, title: str) -> Path:
    """A bar per row (`success_rate` with its Wilson interval `success_ci_low` / `_high`), named `names`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    x = range(len(rows))
    rate = [r["success_rate"] for r in rows]
    err = [[r["success_rate"] - r["success_ci_low"] for r in rows],
           [r["success_ci_high"] - r["success_rate"] for r in rows]]
    ax.bar(x, rate, yerr=err, capsize=4, color=colors[: len(rows)])
    ax.set_xticks(list(x), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


if __name__ == "__main__":
    raise SystemExit(main())
