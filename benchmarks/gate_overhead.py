"""What a learned gate costs per control step: the learner alone vs the learner with each gate's extra work.

Measured side by side on the same env states (a rollout of the expert on `--seeds` transfer-cube seeds, the
learner asked at every state, as during collection), with the preset's policy (ACT, or diffusion with its
observation window; trained for `--train-steps` steps on two expert demonstrations; the timings do not depend on
how well it is trained):

  * `act`:        `PolicyRunner.act` (the learner's proposal, mostly popped from its queued chunk);
  * `first`:      one fresh chunk prediction (`first_actions`), what every doubt candidate costs;
  * `mc_dropout`: `DoubtEstimator` with M stochastic passes, one batched forward of M rows (diffusion: M samples,
                  one batched denoising loop);
  * `ensemble`:   `DoubtEstimator` with K members, K forwards (the members are copies of the same checkpoint:
                  same cost as K distinct ones);
  * `classifier` / `twin_q`: the safe / lazy / thrifty gate networks on the state features.

Prints the median and p95 milliseconds per step of each and the extra seconds a 400-step episode pays. The per
round cost (collection + training + gate fit) of each strategy is in the loop's metrics (`collect_seconds`,
`train_seconds`, `gate_fit_seconds`; `benchmarks/dagger_vs_bc.py` prints them).

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/gate_overhead.py [--config_path configs/transfer_cube_cpu.yaml]
        [--passes 8] [--members 5] [--seeds 2] [--steps 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _checkpoint(config_path: Path, work: Path, train_steps: int):
    """(a checkpoint of the preset's policy trained on two expert demos, the preset's `RunConfig`)."""
    from lerobot_dagger.collection import collect_round, collection_seed
    from lerobot_dagger.config import TrainSettings
    from lerobot_dagger.loop import load_config
    from lerobot_dagger.strategies import BCConfig
    from lerobot_dagger.training import train_policy

    cfg = load_config(config_path)
    collect_round(work / "demos", scene=cfg.scene, collection=cfg.collection, strategy=BCConfig(), round_index=0,
                  seeds=[collection_seed(0, 0, i) for i in range(2)], checkpoint=None)
    settings = TrainSettings(steps=train_steps, batch_size=8, log_freq=max(train_steps, 1))
    return str(train_policy(work / "demos", policy=cfg.policy, output_dir=work / "train", settings=settings)
               .checkpoint_dir), cfg


def _timed(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out[i] = (time.perf_counter() - t0) * 1000
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config_path", type=Path, default=Path("configs/transfer_cube_cpu.yaml"))
    ap.add_argument("--passes", type=int, default=8)
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=200, help="states per seed")
    ap.add_argument("--train-steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    from lerobot_dagger.gating.doubt import DoubtEstimator, DoubtSettings
    from lerobot_dagger.gating.frames import GATE_FEATURE_KEYS, features_of
    from lerobot_dagger.gating.networks import DiscrepancyClassifier, TwinQ, predict
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.schema import observation_to_frame

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt, cfg = _checkpoint(args.config_path, Path(tmp), args.train_steps)
        runner = PolicyRunner(ckpt)
        env, expert = cfg.scene.make_env(), cfg.collection.expert.make(cfg.scene.task)
        observations = []
        for seed in range(args.seeds):
            obs, _ = env.reset(seed=seed)
            expert.reset(seed=seed)
            for _ in range(args.steps):
                observations.append(obs)
                obs, *_ = env.step(expert.act(env.unwrapped.get_state()))
        n = len(observations)
        stacked = {k: np.concatenate([runner.frames(o)[k] for o in observations]) for k in runner.input_keys}
        windows = runner.windows(stacked, np.repeat(np.arange(args.seeds), args.steps))  # each seed an episode
        frames = [{k: v[i:i + 1] for k, v in windows.items()} for i in range(n)]
        keys = [k for k in GATE_FEATURE_KEYS if k in runner.input_keys]
        feats = [features_of(observation_to_frame(o, {k: {} for k in keys}), keys)[None] for o in observations]
        mc = DoubtEstimator(DoubtSettings("mc_dropout", passes=args.passes), runner)
        ens = DoubtEstimator(DoubtSettings("ensemble", members=args.members), runner,
                             [PolicyRunner(ckpt) for _ in range(args.members - 1)])
        clf, q = DiscrepancyClassifier(feats[0].shape[1], [128, 128]).eval(), TwinQ(feats[0].shape[1], 14, [128, 128])
        action = np.zeros((1, 14), np.float32)
        runner.reset()
        arms = {
            "act": lambda i: runner.act(observations[i]),
            "first": lambda i: runner.first_actions(frames[i]),
            f"mc_dropout (M={args.passes})": lambda i: mc.doubt(frames[i]),
            f"ensemble (K={args.members})": lambda i: ens.doubt(frames[i]),
            "classifier": lambda i: predict(clf, feats[i]),
            "twin_q": lambda i: predict(q.eval(), feats[i], action),
        }
        times = {name: _timed(fn, n) for name, fn in arms.items()}
    print(f"preset {args.config_path}, {n} states ({args.seeds} seeds × {args.steps} expert steps), torch threads "
          f"{args.threads}; ms per step")
    print(f"{'arm':<20}{'p50':>8}{'p95':>8}{'s per 400-step episode':>26}")
    for name, t in times.items():
        print(f"{name:<20}{np.median(t):>8.2f}{np.percentile(t, 95):>8.2f}{np.mean(t) * 400 / 1000:>26.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
