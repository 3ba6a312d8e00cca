"""`lerobot-dagger rollout`: a short rollout of each scene that saves camera frames as PNG files.

A smoke test of a fresh install (physics, headless rendering, file output) that needs no policy: the arms follow
a smooth, seeded joint-space sweep around their start pose.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from lerobot_dagger.envs import CAMERAS, TASKS, make_env
from lerobot_dagger.schema import GRIPPER_DIMS


def sweep_action(start: np.ndarray, t: int, phase: np.ndarray, amplitude: float = 0.3) -> np.ndarray:
    """(14,) joint targets: start pose plus a slow sinusoid per joint (period 2 s at 50 Hz); grippers cycle."""
    action = start + amplitude * np.sin(2 * np.pi * t / 100 + phase)
    grippers = list(GRIPPER_DIMS)
    action[grippers] = 0.5 + 0.4 * np.sin(2 * np.pi * t / 100 + phase[grippers])
    return action


def rollout(task: str, out_dir: Path, steps: int, seed: int, cameras: list[str], every: int) -> list[Path]:
    env = make_env(task, obs_type="pixels_agent_pos", cameras=cameras)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, size=14)
    obs, _ = env.reset(seed=seed)
    start = obs["agent_pos"].copy()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for t in tqdm(range(steps), desc=task, unit="step"):
        if t % every == 0:
            for cam, frame in obs["pixels"].items():
                path = out_dir / f"{task}_{cam}_{t:04d}.png"
                Image.fromarray(frame).save(path)
                written.append(path)
        obs, *_ = env.step(sweep_action(start, t, phase))
    env.close()
    return written


def main() -> int:
    parser = argparse.ArgumentParser(prog="lerobot-dagger rollout", description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--every", type=int, default=25, help="save a frame every N steps")
    parser.add_argument("--cameras", nargs="+", default=["top"], choices=CAMERAS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/rollout"))
    args = parser.parse_args()
    for task in args.tasks:
        paths = rollout(task, args.out, args.steps, args.seed, args.cameras, args.every)
        print(f"{task}: {len(paths)} frames in {args.out}")
    return 0
