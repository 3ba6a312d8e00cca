"""BC baseline: record N expert demos, train a preset's policy on them, evaluate on M held-out seeds.

What it does (nothing else):
  1. records `--demos` expert demonstrations of the preset's task/observations into `<workdir>/demos`
     (seeds `collection_seed(cfg.seed, 0, i)`, the same seeds as round 0 of `lerobot-dagger run`; an existing
     dataset with those episodes is reused, see `collect_round`);
  2. trains the preset's `policy` with its `train` settings (steps, batch size, LR scheduler, relative actions)
     from scratch through `lerobot_dagger.training.train_policy` (LeRobot's trainer), the preset's view with mode
     "all" (every demo frame is an expert label, so "labels"/"weighted" would select the same frames; the view's
     other settings, e.g. `--overrides=--train.view.<field>=...`, are kept);
  3. evaluates the final checkpoint on `--eval-episodes` held-out seeds (`eval_seeds(cfg.seed, M)`, disjoint from
     every collection seed) and prints the success rate with its Wilson 95% interval.

Printed: the policy/train settings used, demo count/frames/expert successes, training steps, wall seconds and
steps/s (whole `train()` call: dataset load and checkpoint save included), the final training loss, and
success k/M with the interval. `--threads` sets torch's intra-op threads (1 is much faster than 2 when other
processes share 2 cores; say what you used when you report a number).

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 python benchmarks/bc_baseline.py \\
        --config_path configs/transfer_cube_cpu.yaml --demos 50 --eval-episodes 40 [--workdir DIR] \
        [--overrides=--train.steps=6000 --overrides=--seed=1 ...]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config_path", required=True, help="a RunConfig YAML (configs/*.yaml): task, policy, train")
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--eval-episodes", type=int, default=40)
    ap.add_argument("--overrides", action="append", default=[],
                    help="one draccus override of the preset per use, e.g. --overrides=--train.steps=6000")
    ap.add_argument("--workdir", default="/tmp/bc_baseline")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args()

    import torch

    from lerobot_dagger.collection import collect_round, collection_seed
    from lerobot_dagger.config import EvalSettings
    from lerobot_dagger.evaluate import evaluate
    from lerobot_dagger.loop import load_config
    from lerobot_dagger.training import train_policy

    torch.set_num_threads(args.threads)
    cfg = load_config(Path(args.config_path), args.overrides)
    steps = cfg.train.steps
    work = Path(args.workdir)
    demos = work / "demos"
    seeds = [collection_seed(cfg.seed, 0, i) for i in range(args.demos)]
    t0 = time.perf_counter()
    counts = collect_round(demos, scene=cfg.scene, collection=cfg.collection, strategy=cfg.demos, round_index=0,
                           seeds=seeds, checkpoint=None, repo_id="local/bc_baseline_demos")
    record_s = time.perf_counter() - t0

    p = cfg.policy
    keys = (
        "type", "dim_model", "dim_feedforward", "n_heads", "n_encoder_layers", "n_decoder_layers",
        "chunk_size", "n_action_steps", "temporal_ensemble_coeff", "kl_weight", "dropout", "optimizer_lr",
        "optimizer_weight_decay"
    )
    policy_fields = {k: getattr(p, k) for k in keys if hasattr(p, k)}
    print(
        f"preset {args.config_path}: task={cfg.scene.task} obs={cfg.scene.obs_type} policy={json.dumps(policy_fields)}"
    )
    sched = None if cfg.train.scheduler is None else cfg.train.scheduler.type
    print(
        f"train: steps={steps} batch_size={cfg.train.batch_size} scheduler={sched} "
        f"relative_actions={cfg.train.relative_actions} seed={cfg.seed} view=all threads={args.threads} "
        f"overrides={args.overrides}"
    )
    print(f"demos: {cfg.demos.params()}")
    print(
        f"demos: {args.demos} recorded/reused in {record_s:.0f}s -> {demos}; counts of this call: {json.dumps(counts)}"
    )

    # A fresh folder per call: two runs started in the same second must not share (and overwrite) a checkpoint.
    out = Path(tempfile.mkdtemp(prefix="train_", dir=work)) / "run"
    settings = cfg.train.with_view(mode="all")
    res = train_policy(
        demos, repo_id="local/bc_baseline_demos", policy=p, output_dir=out, settings=settings, seed=cfg.seed
    )
    print(
        f"trained {res.steps} steps on {res.num_frames} frames in {res.seconds:.0f}s "
        f"({res.steps / res.seconds:.2f} steps/s, whole train() call), final loss {res.final_loss:.4f}"
    )

    t0 = time.perf_counter()
    ev = evaluate(
        str(res.checkpoint_dir), cfg.scene, EvalSettings(episodes=args.eval_episodes), seed=cfg.seed, progress=False
    )
    print(
        f"eval: {ev.successes}/{ev.n_episodes} = {ev.success_rate:.1%} success, Wilson 95% "
        f"[{ev.ci_low:.1%}, {ev.ci_high:.1%}], mean max reward stage {ev.mean_max_reward_stage:.2f}, "
        f"held-out seeds eval_seeds({cfg.seed}, {args.eval_episodes}), {time.perf_counter() - t0:.0f}s"
    )
    print(f"checkpoint: {res.checkpoint_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
