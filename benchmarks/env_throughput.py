"""Control steps per second of the lerobot-dagger scenes vs gym-aloha, and of the `state` loop vs raw physics.

Measured side by side in one process, on the same actions (a seeded smooth joint sweep):

1. gym-aloha `pixels_agent_pos` (its dm_control env renders top, angle and front_close at 480x640 every step);
2. lerobot-dagger `pixels_agent_pos`, top camera 480x640 (shadows/reflections/multisampling off by default);
3. lerobot-dagger `state` observations;
4. a raw `mujoco.mj_step` loop of the same model with the same control mapping (the physical limit).

Usage:
    MUJOCO_GL=egl python benchmarks/env_throughput.py [--task transfer_cube] [--pixel-steps 60] [--state-steps 4000]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from lerobot_dagger.envs.aloha.env import AlohaEnv, action_to_ctrl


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="transfer_cube", choices=["transfer_cube", "insertion"])
    parser.add_argument("--pixel-steps", type=int, default=60)
    parser.add_argument("--state-steps", type=int, default=4000)
    args = parser.parse_args()

    from gym_aloha.env import AlohaEnv as GymAlohaEnv

    ours_px = AlohaEnv(args.task, obs_type="pixels_agent_pos", cameras=("top",))
    start = ours_px.reset(seed=0)[0]["agent_pos"]
    px_actions = sweep(args.pixel_steps, start)
    st_actions = sweep(args.state_steps, start)

    ref = GymAlohaEnv(task=args.task, obs_type="pixels_agent_pos")
    ref.reset(seed=0)
    ref.step(px_actions[0])  # warm up GL contexts outside the timed loop
    ours_px.step(px_actions[0])
    ours_px.reset(seed=0)
    ref.reset(seed=0)
    r_ref = rate(ref.step, px_actions)
    r_px = rate(ours_px.step, px_actions)

    ours_state = AlohaEnv(args.task, obs_type="state")
    ours_state.reset(seed=0)
    r_state = rate(ours_state.step, st_actions)

    model = ours_state.model
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = ours_state.data.qpos  # any valid state; throughput does not depend on it much

    def raw(a):
        data.ctrl[:] = action_to_ctrl(a)
        mujoco.mj_step(model, data, 10)

    r_raw = rate(raw, st_actions)

    print(f"task={args.task}  cpu cores={os.cpu_count()}  MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    print(f"{'loop':<46}{'steps/s':>10}{'ms/step':>10}")
    rows = [
        ("gym-aloha pixels_agent_pos (renders 3 cams 480x640)", r_ref),
        ("lerobot-dagger pixels_agent_pos (top 480x640)", r_px),
        ("lerobot-dagger state", r_state),
        ("raw mj_step x10 (physical limit)", r_raw),
    ]
    for name, r in rows:
        print(f"{name:<46}{r:>10.1f}{1000 / r:>10.2f}")
    print(f"speed-up at the same observation vs gym-aloha: {r_px / r_ref:.1f}x (target >= 20x)")
    print(f"state loop / raw physics: {100 * r_state / r_raw:.0f}% (target >= 50%)")
    print(f"({args.pixel_steps} pixel steps, {args.state_steps} state steps, same seeded joint sweep for all loops)")


if __name__ == "__main__":
    main()
