"""Dynamics parity with gym-aloha over full episodes with contacts.

For each seed: the closed-loop expert drives a lerobot-dagger env for a whole episode (grasps, transfer,
insertion: many contacts); the same action sequence is then replayed open loop in gym-aloha's env from the
same `reset(seed)`. Prints the largest |qpos| difference (arms and objects) after 100 steps and over the whole
episode, the step where it first exceeds 1e-6, and both envs' final reward stages. Contacts can amplify tiny
floating-point differences, so the full-episode figure is reported, not asserted.

Usage:
    MUJOCO_GL=egl python benchmarks/parity.py [--tasks transfer_cube insertion] [--seeds 5] [--steps 400]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from lerobot_dagger.envs import TASKS, make_expert
from lerobot_dagger.envs.aloha.env import AlohaEnv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    from gym_aloha.env import AlohaEnv as GymAlohaEnv

    print(
        f"{'task':<14}{'seed':>5}{'max|dq| @100':>14}{'max|dq| episode':>17}{'first >1e-6':>13}{'stage ours/ref':>16}"
    )
    for task in args.tasks:
        expert = make_expert(task)
        for seed in range(args.seeds):
            ours = AlohaEnv(task, obs_type="state")
            ours.reset(seed=seed)
            actions, qpos = [], []
            stage = 0
            for _ in range(args.steps):
                a = expert.act(ours.get_state()).astype(np.float32)
                actions.append(a)
                _, r, *_ = ours.step(a)
                stage = max(stage, int(r))
                qpos.append(ours.data.qpos.copy())
            ref = GymAlohaEnv(task=task, obs_type="pixels_agent_pos")
            # Camera frames do not influence physics: skip rendering them (3 cameras per step in gym-aloha).
            ref._env.physics.render = lambda *a, **k: np.zeros((480, 640, 3), np.uint8)
            ref.reset(seed=seed)
            errs, ref_stage = [], 0
            for a, q in zip(actions, qpos, strict=True):
                _, r, *_ = ref.step(a)
                ref_stage = max(ref_stage, int(r))
                errs.append(np.abs(ref._env.physics.data.qpos - q).max())
            errs = np.array(errs)
            first = int(np.argmax(errs > 1e-6)) if (errs > 1e-6).any() else -1
            at100 = errs[: min(100, len(errs))].max()
            print(f"{task:<14}{seed:>5}{at100:>14.2e}{errs.max():>17.2e}{first:>13}{f'{stage}/{ref_stage}':>16}")
    print(
        f"({args.steps} control steps per episode; actions from the closed-loop expert in our env, replayed open "
        "loop in gym-aloha; 'first >1e-6' is -1 when the bound holds for the whole episode)"
    )


if __name__ == "__main__":
    main()
