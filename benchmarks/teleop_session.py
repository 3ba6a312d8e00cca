"""A scripted teleop session end to end: can it keep the scene's 50 Hz, and what the person sees.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/teleop_session.py --checkpoint CKPT [--episodes 3] \
        [--out outputs/teleop]

Runs `lerobot-dagger teleop`'s session (`teleop.session.run_teleop`) with the scripted device, not paced
(`realtime=False`), on `--episodes` seeds, each to its time limit: the policy acts, the script takes over at step
60, moves the driven arm's tool up for 30 steps, hands back at step 120. It reports the wall time per control step
(policy proposal + IK + physics + recording + the rerun live view), split by who was in control, against the 20 ms
a 50 Hz real-time session allows; writes the live view to `<out>/teleop.rrd` and, with a display (Xvfb works), a
screenshot of MuJoCo's viewer window at the takeover (`<out>/teleop_takeover.png`; without one, the top camera).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("outputs/teleop"))
    args = ap.parse_args()

    from lerobot_dagger import schema
    from lerobot_dagger.collection import open_recorder
    from lerobot_dagger.config import CollectionSettings, SceneSettings, TeleopSettings
    from lerobot_dagger.rerun_logging import LiveView
    from lerobot_dagger.teleop.controls import ScriptedDevice
    from lerobot_dagger.teleop.session import run_teleop

    args.out.mkdir(parents=True, exist_ok=True)
    scene = SceneSettings(task=args.task)
    collection = CollectionSettings(post_success_steps=scene.episode_length)  # every episode runs its full length
    teleop = TeleopSettings(device="scripted", realtime=False, viewer="off")
    ticks = []  # (wall time of the step, human in control)

    class TimedScript(ScriptedDevice):
        """The script, with a clock read at every control step."""

        def read(self):
            ticks.append(time.perf_counter())
            return super().read()

    events, t0 = [], 0
    for _ in range(args.episodes):
        events += [{"step": t0 + 60, "event": "correct"}, {"step": t0 + 61, "move": [0, 0, 1], "steps": 30},
                   {"step": t0 + 120, "event": "correct"}]
        t0 += scene.episode_length + 1
    device = TimedScript(events)
    root = args.out / "dataset"
    if root.exists():
        import shutil

        shutil.rmtree(root)
    recorder, _ = open_recorder(root, scene, collection, "local/teleop")
    with recorder, LiveView("lerobot_dagger/teleop", save_path=args.out / "teleop.rrd", spawn=False) as live:
        report = run_teleop(recorder, checkpoint=args.checkpoint, scene=scene, collection=collection, teleop=teleop,
                            seeds=list(range(args.episodes)), round_index=1, device=device, live=live)

    import pandas as pd

    from lerobot_dagger.integrity import verify
    from lerobot_dagger.provenance import read_episode_table

    frames = pd.concat(pd.read_parquet(p) for p in sorted((root / "data").rglob("*.parquet")))
    human = frames[schema.CONTROL_SOURCE].to_numpy() == int(schema.ControlSource.HUMAN)
    dt = np.diff(np.array(ticks))[: len(frames)] * 1e3
    human = human[: len(dt)]
    print(f"teleop session, {args.task}, {args.episodes} episodes, scripted device, not paced, live view to .rrd, "
          f"{os.cpu_count()} CPUs")
    for name, sel in (("policy in control", ~human), ("person in control", human)):
        print(f"  {name:<18} {sel.sum():5d} steps: {np.median(dt[sel]):5.1f} ms median, "
              f"{np.percentile(dt[sel], 95):5.1f} ms p95 per control step (real time at 50 Hz: 20 ms)")
    print(f"  saved episodes {report.saved}; verify exit {verify(root).exit_code}; "
          f"episodes table: {read_episode_table(root)[['seed', 'length', 'n_expert_labels']].to_dict('records')}")

    first = np.stack(frames[frames["episode_index"] == report.saved[0]][schema.EXECUTED_ACTION].to_numpy())[:60]
    png = args.out / "teleop_takeover.png"
    if os.environ.get("DISPLAY"):
        window_screenshot(scene, first, png)
    else:
        camera_render(args.task, first, png)
    what = "the viewer window" if os.environ.get("DISPLAY") else "the top camera"
    print(f"  wrote {args.out / 'teleop.rrd'} and {png} ({what})")
    (args.out / "teleop_session.json").write_text(json.dumps({
        "policy_ms_median": float(np.median(dt[~human])), "human_ms_median": float(np.median(dt[human])),
        "policy_ms_p95": float(np.percentile(dt[~human], 95)), "human_ms_p95": float(np.percentile(dt[human], 95)),
    }, indent=2))


def camera_render(task: str, actions: np.ndarray, png: Path) -> None:
    """The top camera after replaying `actions` from seed 0 (no display: what the scene looks like at takeover)."""
    from PIL import Image

    from lerobot_dagger.config import SceneSettings

    env = SceneSettings(task=task, obs_type="pixels_agent_pos", cameras=["top"]).make_env()
    env.reset(seed=0)
    for a in actions:
        obs, *_ = env.step(a.astype(np.float32))
    image = obs["pixels"]["top"] if "pixels" in obs else obs["top"]
    Image.fromarray(np.asarray(image)).save(png)
    env.close()


def window_screenshot(scene, actions: np.ndarray, png: Path) -> None:
    """MuJoCo's viewer window as the session opens it (controls overlaid), after replaying `actions` from seed 0,
    grabbed from the X display (works under Xvfb) and cropped to the window."""
    from PIL import ImageGrab

    from lerobot_dagger.config import TeleopSettings
    from lerobot_dagger.teleop.session import close_viewer, open_viewer

    env = scene.make_env()
    env.reset(seed=0)
    viewer = open_viewer(env, TeleopSettings(viewer="on", device="keyboard"))
    for a in actions:
        env.step(a.astype(np.float32))
        viewer.sync()
    time.sleep(0.5)
    viewer.sync()
    img = ImageGrab.grab(xdisplay=os.environ["DISPLAY"])
    box = img.point(lambda v: 255 if v > 8 else 0).convert("L").getbbox()
    img.crop(box).save(png)
    close_viewer(viewer)
    env.close()


if __name__ == "__main__":
    main()
