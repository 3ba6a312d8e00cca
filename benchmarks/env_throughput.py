"""Control steps per second of the lerobot-dagger scenes vs gym-aloha, and of the `state` loop vs raw physics.

Measured side by side in one process, on the same actions (a seeded smooth joint sweep):

1. gym-aloha `pixels_agent_pos` (its dm_control env renders top, angle and front_close at 480x640 every step);
2. lerobot-dagger `pixels_agent_pos`, top camera 480x640 (shadows/reflections/multisampling off by default);
3. lerobot-dagger `state` observations;
4. a raw `mujoco.mj_step` loop of the same model with the same control mapping (the physical limit).

Each loop runs in its own process (see `main`).

Usage:
    MUJOCO_GL=egl python benchmarks/env_throughput.py [--task transfer_cube] [--pixel-steps 60] [--state-steps 4000]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from lerobot_dagger.envs import TASKS
from lerobot_dagger.envs.aloha.env import AlohaEnv
from lerobot_dagger.envs.aloha.robot import action_to_ctrl


def sweep(n: int, start: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 14)
    t = np.arange(n)[:, None] * 0.02
    actions = start + 0.3 * np.sin(2 * np.pi * 0.7 * t + phase)
    actions[:, [6, 13]] = 0.5
    return actions.astype(np.float32)


def rate(fn, actions) -> float:
    t0 = time.perf_counter()
    for a in actions:
        fn(a)
    return len(actions) / (time.perf_counter() - t0)


def measure(loop: str, task: str, n: int) -> float:
    """Control steps/s of one loop, after one warm-up step (GL context creation is not timed)."""
    if loop == "gym_aloha":
        from gym_aloha.env import AlohaEnv as GymAlohaEnv

        env = GymAlohaEnv(task=task, obs_type="pixels_agent_pos")
        start = env.reset(seed=0)[0]["agent_pos"]
        actions = sweep(n + 1, start)
        env.step(actions[0])
        return rate(env.step, actions[1:])
    if loop in ("pixels", "state"):
        env = AlohaEnv(task, obs_type="pixels_agent_pos" if loop == "pixels" else "state", cameras=("top",))
        start = env.reset(seed=0)[0]["agent_pos"]
        actions = sweep(n + 1, start)
        env.step(actions[0])
        return rate(env.step, actions[1:])
    env = AlohaEnv(task, obs_type="state")  # raw: the same model, MuJoCo alone
    start = env.reset(seed=0)[0]["agent_pos"]
    model, data = env.model, env.data
    actions = sweep(n, start)

    def raw(a):
        data.ctrl[:] = action_to_ctrl(a)
        mujoco.mj_step(model, data, 10)

    return rate(raw, actions)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="transfer_cube", choices=list(TASKS))
    parser.add_argument("--pixel-steps", type=int, default=60)
    parser.add_argument("--state-steps", type=int, default=4000)
    args = parser.parse_args()

    # Each loop runs in a fresh process, one after the other: two OpenGL users in one process (dm_control's
    # renderer and MuJoCo's) interfere with each other's contexts and timings.
    ctx = multiprocessing.get_context("spawn")
    loops = [
        ("gym_aloha", args.pixel_steps),
        ("pixels", args.pixel_steps),
        ("state", args.state_steps),
        ("raw", args.state_steps),
    ]
    with ctx.Pool(1) as pool:
        r = {loop: pool.apply(measure, (loop, args.task, n)) for loop, n in loops}
    r_ref, r_px, r_state, r_raw = r["gym_aloha"], r["pixels"], r["state"], r["raw"]

    print(
        f"task={args.task}  cpu cores={os.cpu_count()}  MUJOCO_GL={os.environ.get('MUJOCO_GL')}  load average "
            f"{os.getloadavg()[0]:.1f}"
    )
    print(f"{'loop':<54}{'steps/s':>10}{'ms/step':>10}")
    rows = [
        ("gym-aloha pixels_agent_pos (renders top, angle, vis 480x640)", r_ref),
        ("lerobot-dagger pixels_agent_pos (top 480x640)", r_px),
        ("lerobot-dagger state", r_state),
        ("raw mj_step x10 (physical limit)", r_raw),
    ]
    for name, rr in rows:
        print(f"{name:<54}{rr:>10.1f}{1000 / rr:>10.2f}")
    print(f"speed-up at the same observation vs gym-aloha: {r_px / r_ref:.1f}x (target >= 20x)")
    print(f"state loop / raw physics: {100 * r_state / r_raw:.0f}% (target >= 50%)")
    print(
        f"({args.pixel_steps} pixel steps, {args.state_steps} state steps, the same seeded joint sweep; each loop in "
        "its own process, one at a time, after one untimed warm-up step)"
    )


if __name__ == "__main__":
    main()
