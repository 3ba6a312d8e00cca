"""Subprocess for the SIGKILL tests: record episodes, then stop mid-episode (or mid-save) and wait to be killed.

usage: python recorder_kill_helper.py ROOT N_SAVED MODE   (MODE: "mid_episode" | "mid_save")
Prints "READY <n>" once `n` episodes are durable and the process is in the state to be killed in.
"""

import sys
import time
from pathlib import Path

from fixtures import STATE_FEATURES, T, expert_window_frames

from lerobot_dagger.envs import make_env
from lerobot_dagger.provenance import EpisodeMeta
from lerobot_dagger.recorder import DaggerRecorder


def main():
    root, n, mode = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    env = make_env("transfer_cube", obs_type="state")
    rec = DaggerRecorder.create(root, repo_id="local/kill", fps=50, features=STATE_FEATURES, task="cube")
    for ep in range(n):
        for f in expert_window_frames(env, ep):
            rec.add_frame(f)
        rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=ep, success=bool(ep % 2)))
    rec.flush()
    for i, f in enumerate(expert_window_frames(env, 99)):
        rec.add_frame(f)
        if i == T // 2 and mode == "mid_episode":
            break
    if mode == "mid_save":
        rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=99))  # in flight when killed
    print(f"READY {n}", flush=True)
    time.sleep(600)


if __name__ == "__main__":
    main()
