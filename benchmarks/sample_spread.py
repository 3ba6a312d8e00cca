"""How far apart a stochastic policy's actions are at one state: a diffusion checkpoint's per-sample spread.

A diffusion policy samples its chunk from noise; where every demonstration acts alike, a well-fit model gives
nearly the same action on every draw. The preset's scripted expert drives one episode in its scene (the first
held-out seed of `--seed`, `eval_seeds`); at every `--every`-th step the policy's queues are reset and
`--samples` chunks are drawn from that step's observation (so a 2-step observation window holds the frame
twice). Printed per checkpoint: the mean and largest over states of the per-dim standard deviation of the first
action (its largest dim, action units: rad, gripper fraction), and the mean over states of the largest
|mean first action - expert label| over the arm joints. Torch draws from `torch.manual_seed(--seed)` per
checkpoint.

Usage:
    MUJOCO_GL=egl python benchmarks/sample_spread.py CKPT [CKPT ...] \\
        [--config_path configs/transfer_cube_diffusion_cpu.yaml] [--every 20] [--samples 8]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def spread(checkpoint, cfg, *, seed: int, every: int, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(S,) largest per-dim std of the first action over `samples` draws and (S,) largest |mean draw − label| over
    the arm joints, at every `every`-th state of `cfg`'s expert episode from `eval_seeds(seed, 1)[0]`."""
    import torch

    from lerobot_dagger.evaluate import eval_seeds
    from lerobot_dagger.policy_runner import PolicyRunner

    env = cfg.scene.make_env()
    expert = cfg.collection.expert.make(cfg.scene.task)
    torch.manual_seed(seed)
    runner = PolicyRunner(checkpoint)
    obs, _ = env.reset(seed=eval_seeds(seed, 1)[0])
    stds, errors = [], []
    for t in range(cfg.scene.episode_length):
        label = expert.act(env.unwrapped.get_state())
        if t % every == 0:
            draws = []
            for _ in range(samples):
                runner.reset()
                draws.append(runner.act(obs))
            draws = np.asarray(draws)
            stds.append(draws.std(axis=0).max())
            gap = np.abs(draws.mean(axis=0) - label)
            errors.append(max(gap[:6].max(), gap[7:13].max()))
        obs, *_ = env.step(label)
    env.close()
    return np.asarray(stds), np.asarray(errors)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", help="pretrained_model folders (or run / step folders)")
    parser.add_argument("--config_path", type=Path, default=Path("configs/transfer_cube_diffusion_cpu.yaml"),
                        help="the preset whose scene and expert to use")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=20, help="sample at every N-th step of the expert's episode")
    parser.add_argument("--samples", type=int, default=8, help="chunks drawn per state")
    args = parser.parse_args(argv)
    if args.every < 1 or args.samples < 2:
        parser.error(f"--every={args.every} / --samples={args.samples}: expected --every >= 1, --samples >= 2")

    import torch

    from lerobot_dagger.checkpoints import resolve_checkpoint
    from lerobot_dagger.evaluate import eval_seeds
    from lerobot_dagger.lerobot_compat.policy_config import load_policy_config
    from lerobot_dagger.loop import load_config

    torch.set_num_threads(1)
    cfg = load_config(args.config_path, [])
    print(f"{args.config_path}: task {cfg.scene.task}, its expert's episode from held-out seed "
          f"{eval_seeds(args.seed, 1)[0]}, every {args.every} steps, {args.samples} samples per state, 1 torch thread")
    for checkpoint in args.checkpoints:
        stds, errors = spread(checkpoint, cfg, seed=args.seed, every=args.every, samples=args.samples)
        policy = load_policy_config(resolve_checkpoint(checkpoint))
        print(f"{checkpoint} ({policy.type}, prediction_type={getattr(policy, 'prediction_type', '-')}): "
              f"{len(stds)} states, first-action std (largest dim) mean {stds.mean():.4f} max {stds.max():.4f}; "
              f"|mean - label| (largest arm joint) mean {errors.mean():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
