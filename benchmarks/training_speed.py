"""Training steps per second on CPU: LeRobot's stock data path vs lerobot-dagger's in-memory `TrainingView`.

Both arms run the real `lerobot.scripts.lerobot_train.train` with the same `TrainPipelineConfig`
(`lerobot_dagger.training.make_train_config`), the same seed and the same small state-only ACT; the only
difference is the dataset/sampler the trainer iterates:

  * stock:  `train(cfg)` untouched (LeRobotDataset → HF datasets + delta timestamps per sample,
            `EpisodeAwareSampler`);
  * view:   `train_policy(..., view=TrainingViewConfig(mode=...))` (the same trainer with `TrainingView` +
            `WeightedFrameSampler` swapped in).

What is measured, per arm and repetition (arms alternate so that load from other processes on the shared cores
hits both alike):
  * steady-state steps/s of the whole training loop (data + preprocessor + forward/backward/step), from the
    wall-clock times at which successive `update_policy` calls return, skipping the first `--warmup` steps;
  * wall seconds of the whole `train()` call (dataset loading, model construction, checkpoint saving included).
Separately, the data path alone: milliseconds per batch to draw `--batch-size` items through a
`DataLoader(num_workers=0)` from the stock dataset vs the view (no model).

The dataset is written once (LeRobotDataset v3, state-only, `--episodes` × `--length` frames of transfer-cube
rollouts under a smooth action, with a synthetic correction every 100 frames) into `--workdir`.

Usage:
    HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 MUJOCO_GL=egl python benchmarks/training_speed.py \\
        [--steps 60] [--warmup 10] [--reps 2] [--episodes 10] [--length 400] [--mode all]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import logging

# torchcodec cannot load its FFmpeg libs here and LeRobot logs a long traceback before falling back to pyav; this
# benchmark reads no video, so keep that out of the report.
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

import numpy as np  # noqa: E402  (after the logging set-up above)
import torch  # noqa: E402

REPO_ID = "local/training_speed"


def write_dataset(root: Path, episodes: int, length: int) -> Path:
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.envs import make_env
    from lerobot_dagger.schema import dagger_features, observation_features

    if (root / "meta" / "info.json").is_file():
        return root
    shutil.rmtree(root, ignore_errors=True)
    ds = LeRobotDataset.create(repo_id=REPO_ID, root=root, fps=50, features=observation_features(7) | dagger_features(),
                               robot_type="aloha", use_videos=False)
    env = make_env("transfer_cube", obs_type="state")
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        q0 = obs["agent_pos"].astype(np.float32)
        for t in range(length):
            a = (q0 + 0.1 * np.sin(t / 10.0 + np.arange(14) / 3.0)).astype(np.float32)
            itv = ep > 0 and 40 <= t % 100 < 40 + 5 + (t // 100) * 5  # corrections of 5..20 frames
            ds.add_frame({
                "observation.state": obs["agent_pos"].astype(np.float32),
                "observation.environment_state": obs["environment_state"].astype(np.float32),
                "action": a, "intervention": np.array([itv]), "control_source": np.array([int(itv)]),
                "expert_labeled": np.array([ep == 0 or itv]), "policy_action": a, "expert_action": a,
                "executed_action": a, "gate_score": np.array([np.nan], np.float32), "segment": np.array([2 * itv]),
                "dagger_round": np.array([min(ep, 3)]), "task": "Transfer the cube",
            })
            obs, *_ = env.step(a)
        ds.save_episode()
    ds.finalize()
    env.close()
    return root


def act_config():
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(dim_model=128, dim_feedforward=512, n_encoder_layers=2, n_decoder_layers=1, chunk_size=20,
                     n_action_steps=20, pretrained_backbone_weights=None, device="cpu", push_to_hub=False)


class StepClock:
    """Wraps `lerobot_train.update_policy` to record when each step returns (composes with train_policy's hooks)."""

    def __init__(self):
        import lerobot.scripts.lerobot_train as lt

        self.lt, self.times, self.original = lt, [], lt.update_policy
        self.data_s, self.update_s = [], []  # LeRobot's own per-step timings (its MetricsTracker)

    def __enter__(self):
        def timed(train_metrics, *args, **kwargs):
            out = self.original(train_metrics, *args, **kwargs)
            self.times.append(time.perf_counter())
            self.data_s.append(train_metrics.dataloading_s.val)
            self.update_s.append(train_metrics.update_s.val)
            return out

        self.lt.update_policy = timed
        return self

    def __exit__(self, *exc):
        self.lt.update_policy = self.original

    def summary(self, warmup: int) -> dict:
        """Steady-state steps/s, and the median per-step data / update seconds as LeRobot's tracker times them."""
        t = self.times[warmup:]
        return {
            "steps_per_s": (len(t) - 1) / (t[-1] - t[0]),
            "data_s": statistics.median(self.data_s[warmup:]),
            "update_s": statistics.median(self.update_s[warmup:]),
        }


def run_stock(root: Path, out: Path, steps: int, batch_size: int, warmup: int) -> tuple[dict, float]:
    import lerobot.scripts.lerobot_train as lt

    from lerobot_dagger.lerobot_compat.trainer import plain_argv
    from lerobot_dagger.training import make_train_config

    cfg = make_train_config(root, repo_id=REPO_ID, policy=act_config(), output_dir=out, steps=steps,
                            batch_size=batch_size, episodes=None, seed=0, num_workers=0, log_freq=10_000, save_freq=0)
    t0 = time.perf_counter()
    with plain_argv(), StepClock() as clock:
        lt.train(cfg)
    return clock.summary(warmup), time.perf_counter() - t0


def run_view(root: Path, out: Path, steps: int, batch_size: int, warmup: int, mode: str) -> tuple[dict, float]:
    from lerobot_dagger.config import TrainingViewConfig, TrainSettings
    from lerobot_dagger.training import train_policy

    settings = TrainSettings(steps=steps, batch_size=batch_size, view=TrainingViewConfig(mode=mode), log_freq=10_000)
    with StepClock() as clock:
        r = train_policy(root, repo_id=REPO_ID, policy=act_config(), output_dir=out, settings=settings, seed=0)
    return clock.summary(warmup), r.seconds


def data_path_ms(root: Path, batch_size: int, batches: int) -> tuple[float, float]:
    """ms per batch through DataLoader(num_workers=0), stock dataset vs view (mode "all"), same sampler order."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.sampler import EpisodeAwareSampler

    from lerobot_dagger.training_view import TrainingView

    chunk = {"action": [i / 50 for i in range(20)]}
    stock = LeRobotDataset(REPO_ID, root=root, delta_timestamps=chunk, return_uint8=True)
    view = TrainingView(stock)
    res = []
    for ds in (stock, view):
        sampler = EpisodeAwareSampler(
            stock.meta.episodes["dataset_from_index"], stock.meta.episodes["dataset_to_index"], shuffle=True, seed=0
        )
        it = iter(torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=0))
        next(it)
        t0 = time.perf_counter()
        for _ in range(batches):
            next(it)
        res.append((time.perf_counter() - t0) / batches * 1000)
    return res[0], res[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--length", type=int, default=400)
    ap.add_argument("--mode", default="all", choices=["all", "labels", "weighted"])
    ap.add_argument("--data-batches", type=int, default=20)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "lerobot_dagger_training_speed")
    args = ap.parse_args()

    root = write_dataset(args.workdir / "dataset", args.episodes, args.length)
    logging.disable(logging.INFO)  # keep the trainer's per-run config dump out of the report
    print(f"dataset: {root} ({args.episodes} episodes x {args.length} frames, state-only)")
    print(
        f"policy: ACT dim_model=128 dim_feedforward=512 enc=2 dec=1 vae_enc=4 chunk=20, batch {args.batch_size}, "
        f"cpu, torch threads {torch.get_num_threads()}, os.cpu_count()={os.cpu_count()}, num_workers=0"
    )

    stock_ms, view_ms = data_path_ms(root, args.batch_size, args.data_batches)
    print(
        f"data path alone ({args.data_batches} batches of {args.batch_size}): stock {stock_ms:.1f} ms/batch, "
        f"view {view_ms:.1f} ms/batch ({stock_ms / view_ms:.0f}x)"
    )

    names = ["stock", f"view[{args.mode}]"]
    runs: dict[str, list[dict]] = {k: [] for k in names}
    for rep in range(args.reps):
        for name in names:
            out = args.workdir / f"run_{name.replace('[', '_').replace(']', '')}_{rep}"
            shutil.rmtree(out, ignore_errors=True)
            if name == "stock":
                m, wall = run_stock(root, out, args.steps, args.batch_size, args.warmup)
            else:
                m, wall = run_view(root, out, args.steps, args.batch_size, args.warmup, args.mode)
            runs[name].append(m | {"wall": wall})
            print(
                f"  rep {rep} {name:>14}: {m['steps_per_s']:5.2f} steps/s (steps {args.warmup + 1}..{args.steps}); "
                f"per step data {m['data_s'] * 1000:6.1f} ms, update {m['update_s'] * 1000:6.1f} ms (medians); "
                f"train() wall {wall:5.1f} s",
                flush=True,
            )
    print("summary (median over reps):")
    med = {n: {k: statistics.median(r[k] for r in runs[n]) for k in runs[n][0]} for n in names}
    for n in names:
        m = med[n]
        print(
            f"  {n:>14}: {m['steps_per_s']:5.2f} steps/s; data {m['data_s'] * 1000:6.1f} ms + update "
            f"{m['update_s'] * 1000:6.1f} ms per step; train() wall {m['wall']:5.1f} s"
        )
    print(
        f"  training-loop speed-up view/stock: {med[names[1]]['steps_per_s'] / med['stock']['steps_per_s']:.2f}x; "
        f"data time per step {med['stock']['data_s'] / med[names[1]]['data_s']:.0f}x lower"
    )


if __name__ == "__main__":
    main()
