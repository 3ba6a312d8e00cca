"""BC success against the number of demonstrations: where behaviour cloning has headroom at small label budgets.

What it does, per task preset and training seed S:
  1. records max(--demos) expert demonstrations once, as nested groups: the first N demos of any N in --demos are
     rounds 0..k of one dataset (`<out>/<preset>/seed<S>/demos`), so the 10-demo set contains the 5-demo set;
     episode seeds follow `collection_seed(S, round, i)`, and an existing dataset is reused;
  2. for each N, trains the preset's policy with its `train` settings from scratch on those N demos (view "all",
     seed S) through LeRobot's trainer (`training.train_policy`);
  3. evaluates each checkpoint on --eval-episodes held-out seeds (`eval_seeds(S, M)`, the same for every N).
Every (preset, S, N) result is one JSON row in `<out>/bc_scaling.jsonl` (reused when the script runs again), the
table is printed and `<out>/bc_scaling.png` plots success with its Wilson 95% interval against N, one line per
preset and seed.

Usage:
    MUJOCO_GL=egl python benchmarks/bc_scaling.py --configs configs/transfer_cube_cpu.yaml configs/insertion_cpu.yaml \\
        --demos 5 10 20 50 --seeds 0 1 --eval-episodes 200 --out outputs/bc_scaling [--overrides=--train.steps=3000]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def demo_rounds(demos: list[int]) -> list[tuple[int, int]]:
    """(round, episodes in it) of the nested demo groups: round k holds demos[k] - demos[k-1] new episodes."""
    sizes = sorted(set(demos))
    return [(k, n - (sizes[k - 1] if k else 0)) for k, n in enumerate(sizes)]


def read_rows(results: Path) -> list[dict]:
    """The result rows written so far (by this process or another sharing --out)."""
    return [json.loads(line) for line in results.read_text().splitlines()] if results.exists() else []


def run_job(cfg, config_path: Path, seed: int, n_demos: int, rounds: list[int], demos_root: Path, out: Path,
            eval_episodes: int) -> dict:
    """Train on the first `n_demos` demos (rounds `rounds`) and evaluate; returns the result row."""
    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.evaluate import evaluate
    from lerobot_dagger.training import train_policy

    t0 = time.perf_counter()
    settings = cfg.train.with_view(mode="all")
    res = train_policy(demos_root, policy=cfg.policy, output_dir=out, settings=settings, rounds=rounds, seed=seed,
                       repo_id=f"local/{demos_root.parent.name}")
    ev = evaluate(str(res.checkpoint_dir), cfg.scene, EvalSettings(episodes=eval_episodes), seed=seed, progress=False)
    return {"preset": config_path.stem, "task": cfg.scene.task, "seed": seed, "demos": n_demos,
            "demo_frames": res.num_frames, "train_steps": res.steps, "train_seconds": round(res.seconds, 1),
            "wall_seconds": round(time.perf_counter() - t0, 1), "checkpoint": str(res.checkpoint_dir), **ev.as_dict()}


def plot(rows: list[dict], path: Path) -> Path:
    """Success (Wilson 95% band) against demos, one line per preset and seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (preset, seed) in sorted({(r["preset"], r["seed"]) for r in rows}):
        sel = sorted((r for r in rows if r["preset"] == preset and r["seed"] == seed), key=lambda r: r["demos"])
        x = [r["demos"] for r in sel]
        line, = ax.plot(x, [100 * r["success_rate"] for r in sel], marker="o", label=f"{preset} seed {seed}")
        ax.fill_between(x, [100 * r["success_ci_low"] for r in sel], [100 * r["success_ci_high"] for r in sel],
                        color=line.get_color(), alpha=0.15)
    ax.set_xscale("log")
    ax.set_xticks(sorted({r["demos"] for r in rows}), [str(d) for d in sorted({r["demos"] for r in rows})])
    ax.set_xlabel("expert demonstrations")
    ax.set_ylabel("success on held-out seeds (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("BC success vs demonstrations (Wilson 95%)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", type=Path, required=True, help="RunConfig presets (configs/*.yaml)")
    ap.add_argument("--demos", nargs="+", type=int, default=[5, 10, 20, 50])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("outputs/bc_scaling"))
    ap.add_argument("--overrides", action="append", default=[],
                    help="one draccus override of every preset per use, e.g. --overrides=--train.steps=3000")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--train", nargs="+", type=int, default=None,
                    help="train only these N of --demos (default all), in this order: two processes with the same "
                         "--demos and --out split the trainings over one nested demo set (a training another "
                         "process holds is skipped, a finished one reused)")
    args = ap.parse_args(argv)
    if min(args.demos) < 1 or min(args.seeds) < 0 or args.eval_episodes < 1:
        ap.error(f"--demos must be >= 1, --seeds >= 0, --eval-episodes >= 1; got {args.demos}, {args.seeds}, "
                 f"{args.eval_episodes}")
    sizes = sorted(set(args.demos))
    train = sizes if args.train is None else args.train
    if not set(train) <= set(sizes):
        ap.error(f"--train {args.train}: each N must be one of --demos {sizes}")

    import torch

    from lerobot_dagger.collection import collect_round, collection_seed
    from lerobot_dagger.dataset_lock import DatasetLock, DatasetLockedError
    from lerobot_dagger.loop import load_config

    torch.set_num_threads(args.threads)
    results = args.out / "bc_scaling.jsonl"
    groups = demo_rounds(args.demos)
    for config_path in args.configs:
        for seed in args.seeds:
            cfg = load_config(config_path, [f"--seed={seed}", *args.overrides])
            work = args.out / config_path.stem / f"seed{seed}"
            for rnd, n in groups:  # nested demo groups; recorded episodes are skipped on a rerun
                collect_round(work / "demos", scene=cfg.scene, collection=cfg.collection, strategy=cfg.demos,
                              round_index=rnd, seeds=[collection_seed(seed, rnd, i) for i in range(n)],
                              checkpoint=None, repo_id=f"local/{work.name}")
            for n_demos in train:
                out = work / f"train_{n_demos:03d}"
                try:  # one process per training: another process sharing --out may hold this one
                    lock = DatasetLock(out).acquire()
                except DatasetLockedError as exc:
                    print(f"skipped {config_path.stem} seed {seed} demos {n_demos}: {exc}")
                    continue
                with lock:
                    if (config_path.stem, seed, n_demos) in {(r["preset"], r["seed"], r["demos"])
                                                             for r in read_rows(results)}:
                        continue
                    if out.exists():  # an unfinished training (killed): start it again
                        shutil.rmtree(out)
                    row = run_job(cfg, config_path, seed, n_demos, list(range(sizes.index(n_demos) + 1)),
                                  work / "demos", out, args.eval_episodes)
                    with results.open("a") as f:
                        f.write(json.dumps(row) + "\n")
    rows = read_rows(results)
    print(f"BC success vs demos: {args.configs} seeds {args.seeds}, eval on {args.eval_episodes} held-out seeds, "
          f"torch threads {args.threads}, overrides {args.overrides}")
    print(f"{'preset':<20}{'seed':>5}{'demos':>7}{'frames':>8}{'success':>9}{'Wilson 95%':>16}{'train s':>9}")
    for r in sorted(rows, key=lambda r: (r["preset"], r["seed"], r["demos"])):
        ci = f"[{100 * r['success_ci_low']:.0f}, {100 * r['success_ci_high']:.0f}]"
        print(f"{r['preset']:<20}{r['seed']:>5}{r['demos']:>7}{r['demo_frames']:>8}{100 * r['success_rate']:>8.1f}%"
              f"{ci:>16}{r['train_seconds']:>9.0f}")
    print(f"results: {results}; plot: {plot(rows, args.out / 'bc_scaling.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
