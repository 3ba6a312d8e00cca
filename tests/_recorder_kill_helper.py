"""Subprocess for the SIGKILL test: record episodes, then stop mid-episode (or mid-save) and wait to be killed.

usage: python _recorder_kill_helper.py ROOT N_SAVED MODE   (MODE: "mid_episode" | "mid_save")
Prints "READY <n>" once `n` episodes are durable and the process is in the state to be killed in.
"""

import sys
import time
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.envs import make_env
from lerobot_dagger.recorder import DaggerRecorder, EpisodeMeta

T = 30


def frames(env, seed):
    obs, _ = env.reset(seed=seed)
    q0 = obs["agent_pos"].astype(np.float32)
    feats = features()
    for t in range(T):
        a = q0 + np.float32(0.05 * np.sin(t / 10))
        exp = 10 <= t < 20
        yield {**schema.observation_to_frame(obs, feats), "action": a, "intervention": np.array([exp]),
               "control_source": np.array([int(exp)]), "expert_labeled": np.array([exp]), "policy_action": a,
               "expert_action": a if exp else np.full(14, np.nan, np.float32), "executed_action": a,
               "gate_score": np.array([np.nan], np.float32), "segment": np.array([0])}
        obs, *_ = env.step(a)


def features():
    return {**schema.observation_features(7), **schema.dagger_features()}


def main():
    root, n, mode = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    env = make_env("transfer_cube", obs_type="state")
    rec = DaggerRecorder.create(root, repo_id="local/kill", fps=50, features=features(), task="cube")
    for ep in range(n):
        for f in frames(env, ep):
            rec.add_frame(f)
        rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=ep, success=bool(ep % 2)))
    rec.flush()
    for i, f in enumerate(frames(env, 99)):
        rec.add_frame(f)
        if i == T // 2 and mode == "mid_episode":
            break
    if mode == "mid_save":
        rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=99))  # in flight when killed
    print(f"READY {n}", flush=True)
    time.sleep(600)


if __name__ == "__main__":
    main()
