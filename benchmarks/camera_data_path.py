"""Camera frames for training on CPU: video (LeRobot's MP4, decoded per sample) against PNG images in the parquet
files, side by side, against what the trainer consumes.

For each image size and storage, in one run on the same machine:
  * record `--demos` expert demonstrations of transfer cube with the top camera (the plugin's `collect_round`,
    `use_videos` true / false), and report the dataset's size on disk;
  * decode: samples/s of `LeRobotDataset[i]` at random indices with ACT's windows (a 20-step action chunk; one
    camera frame per sample), through PyAV (torchcodec does not load here), one process, no DataLoader workers:
    this is the data path of every training, the plugin's `TrainingView` included (it takes camera frames from
    LeRobot's reader);
  * train: samples/s of the forward + backward + Adam step of the CPU presets' ACT size (dim 128, 2 encoder /
    1 decoder layers, chunk 20) with ResNet-18 from scratch, batch `--batch`, on random tensors of that size.
The decode rate must exceed the training rate for the data path not to be the bottleneck.

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/camera_data_path.py [--sizes 96x128 120x160 240x320]
        [--demos 2] [--samples 200] [--batch 8] [--steps 10]
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec's load error, then pyav

import numpy as np  # noqa: E402
import torch  # noqa: E402

CHUNK = 20


def record(root: Path, size: tuple[int, int], demos: int, use_videos: bool) -> float:
    """Record the demos; returns the seconds it took."""
    from lerobot_dagger.collection import collect_round, collection_seed
    from lerobot_dagger.config import CollectionSettings, SceneSettings
    from lerobot_dagger.strategies import BCConfig

    scene = SceneSettings(obs_type="pixels_agent_pos", cameras=["top"], observation_height=size[0],
                          observation_width=size[1])
    t0 = time.perf_counter()
    collect_round(root, scene=scene, collection=CollectionSettings(use_videos=use_videos), strategy=BCConfig(),
                  round_index=0, seeds=[collection_seed(0, 0, i) for i in range(demos)], checkpoint=None,
                  repo_id=f"local/{root.name}")
    return time.perf_counter() - t0


def decode_rate(root: Path, samples: int) -> float:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav",
                        delta_timestamps={"action": [i / 50 for i in range(CHUNK)]})
    idx = np.random.default_rng(0).integers(0, len(ds), samples)
    ds[int(idx[0])]  # open the files once
    t0 = time.perf_counter()
    for i in idx:
        ds[int(i)]
    return samples / (time.perf_counter() - t0)


def train_rate(size: tuple[int, int], batch: int, steps: int) -> float:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    h, w = size
    cfg = ACTConfig(dim_model=128, n_encoder_layers=2, n_decoder_layers=1, chunk_size=CHUNK, n_action_steps=CHUNK,
                    pretrained_backbone_weights=None, device="cpu",
                    input_features={"observation.state": PolicyFeature(FeatureType.STATE, (14,)),
                                    "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, h, w))},
                    output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))})
    policy = ACTPolicy(cfg)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    b = {"observation.state": torch.randn(batch, 14, generator=g),
         "observation.images.top": torch.rand(batch, 3, h, w, generator=g),
         "action": torch.randn(batch, CHUNK, 14, generator=g), "action_is_pad": torch.zeros(batch, CHUNK, dtype=bool)}
    times = []
    for _ in range(steps + 2):
        t0 = time.perf_counter()
        loss, _ = policy.forward(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch / float(np.median(times[2:]))


def main(argv: list[str] | None = None) -> int:
    from lerobot_dagger.provenance import read_episode_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["96x128", "120x160", "240x320"], help="HxW image sizes")
    ap.add_argument("--demos", type=int, default=2, help="expert demonstrations per dataset")
    ap.add_argument("--samples", type=int, default=200, help="random samples decoded per dataset")
    ap.add_argument("--batch", type=int, default=8, help="training batch size")
    ap.add_argument("--steps", type=int, default=10, help="timed training steps (median)")
    ap.add_argument("--workdir", type=Path, default=None, help="where the datasets go (default: a temp dir)")
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="camera_data_path_"))
    print(f"torch threads {torch.get_num_threads()}; {args.demos} demos per dataset; decode: {args.samples} samples; "
          f"train: batch {args.batch}, median of {args.steps} steps")
    print(f"{'size':>8} {'storage':>7} {'frames':>6} {'MB':>7} {'record s':>8} {'decode/s':>9} {'train/s':>8} "
          f"{'decode/train':>12}")
    for text in args.sizes:
        size = tuple(int(v) for v in text.split("x"))
        trained = train_rate(size, args.batch, args.steps)
        for storage in ("video", "image"):
            root = work / f"{text}_{storage}"
            shutil.rmtree(root, ignore_errors=True)
            seconds = record(root, size, args.demos, storage == "video")
            mb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20
            frames = int(read_episode_table(root)["length"].sum())
            decoded = decode_rate(root, args.samples)
            print(f"{text:>8} {storage:>7} {frames:>6} {mb:>7.1f} {seconds:>8.1f} {decoded:>9.1f} {trained:>8.1f} "
                  f"{decoded / trained:>12.2f}", flush=True)
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
