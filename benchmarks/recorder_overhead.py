"""Recorder overhead on a state-only collection loop, and video encoding speed of camera streams.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 python benchmarks/recorder_overhead.py \
        [--episodes 6] [--steps 400] [--rounds 3] [--video-frames 100] [--codecs libsvtav1,h264]

Part 1 runs the same loop (reset, `steps` env steps with a smooth action) without recording ("baseline") and with
`DaggerRecorder` (background and synchronous saving, both fsync'ing each episode before its commit, and background
saving without fsync: the cost of durable commits), side by side: `rounds` rounds, each running every variant
once in a rotating order (so load drifts of a shared machine hit all variants alike), after a warm-up of every
variant. The recorded variants build the frame dicts (`observation_to_frame` + the DAgger columns), call
`add_frame` per step and `save_episode` per episode, and include `close()`, i.e. until every episode is durable.
It reports the median and minimum wall time per variant, the overhead against the baseline (medians), and where the
recorded variants spend their extra time in the loop thread (frame building, `add_frame`, `save_episode` / `close`).
Part 1b does the same for the product's own collection loop (`lerobot_dagger.rollout.run_episode` with the
expert labelling and acting at every step, as when recording demonstrations): not recording vs recording.
Part 2 records `video-frames` frames of one 240x320 camera per codec and reports encode throughput (frames / s of
`save_episode`+`flush`, PNG staging included) against the 50 fps real-time bar.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering of the camera part; before mujoco is imported

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.envs import make_env
from lerobot_dagger.provenance import EpisodeMeta
from lerobot_dagger.recorder import DaggerRecorder, WriterOptions


def dagger_cols(a: np.ndarray, t: int) -> dict:
    exp = 100 <= t < 150
    return {"action": a, "intervention": np.array([exp]), "control_source": np.array([int(exp)]),
            "expert_labeled": np.array([exp]), "policy_action": a,
            "expert_action": a if exp else np.full(14, np.nan, np.float32), "executed_action": a,
            "gate_score": np.array([0.1], np.float32), "segment": np.array([0])}


def run_loop(env, episodes: int, steps: int, rec: DaggerRecorder | None, features: dict) -> dict:
    """One run; returns wall time and the loop thread's time in frame building / add_frame / save_episode+close."""
    clock = time.perf_counter
    t_build = t_add = t_save = 0.0
    cpu0, thread0 = time.process_time(), time.thread_time()
    t0 = clock()
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        q0 = obs["agent_pos"].astype(np.float32)
        for t in range(steps):
            a = q0 + np.float32(0.05 * np.sin(t / 20))
            if rec is not None:
                ta = clock()
                frame = {**schema.observation_to_frame(obs, features), **dagger_cols(a, t)}
                tb = clock()
                rec.add_frame(frame)
                tc = clock()
                t_build += tb - ta
                t_add += tc - tb
            obs, *_ = env.step(a)
        if rec is not None:
            ta = clock()
            rec.save_episode(EpisodeMeta(round=1, strategy="bench", seed=ep, success=False))
            t_save += clock() - ta
    if rec is not None:
        ta = clock()
        rec.close()
        t_save += clock() - ta
    wall = clock() - t0
    return {"wall": wall, "cpu": time.process_time() - cpu0, "thread": time.thread_time() - thread0,
            "build": t_build, "add": t_add, "save": t_save}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dir", default=None, help="where the datasets are written (default: the system temp dir)")
    ap.add_argument("--video-frames", type=int, default=100)
    ap.add_argument("--codecs", default="libsvtav1,h264")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rec_bench_", dir=args.dir))
    try:
        env = make_env("transfer_cube", obs_type="state")
        feats = {**schema.observation_features(7), **schema.dagger_features()}
        # "background" and "sync" fsync each episode before its commit (the default, `WriterOptions.durable`);
        # "no_fsync" is "background" without it.
        variants = ("baseline", "background", "no_fsync", "sync")

        def run(name: str, episodes: int, steps: int) -> dict:
            rec = None
            if name != "baseline":
                rec = DaggerRecorder.create(tmp / f"{name}_{time.time_ns()}", repo_id="local/bench", fps=50,
                                            features=feats, task="cube",
                                            writer=WriterOptions(background=(name != "sync"),
                                                                 durable=(name != "no_fsync")))
            return run_loop(env, episodes, steps, rec, feats)

        for name in variants:  # warm-up: imports, caches, first-file costs
            run(name, 2, 50)
        res: dict[str, list[dict]] = {v: [] for v in variants}
        for r in range(args.rounds):
            for name in variants[r % len(variants):] + variants[:r % len(variants)]:
                res[name].append(run(name, args.episodes, args.steps))
        med = {v: float(np.median([x["wall"] for x in res[v]])) for v in variants}
        n_frames = args.episodes * args.steps
        load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",) * 3
        print(f"state-only loop, {args.episodes} episodes x {args.steps} steps, {args.rounds} rounds "
              f"(rotating order), {os.cpu_count()} CPUs, load average {load[0]:.1f}, datasets in {tmp}")
        for v in variants:
            walls = [x["wall"] for x in res[v]]
            line = (f"  {v:<11} median {med[v]:6.2f} s  min {min(walls):6.2f} s  {med[v] / args.episodes * 1e3:6.0f} "
                    f"ms/episode  overhead {100 * (med[v] / med['baseline'] - 1):+6.1f} %")
            if v != "baseline":
                m = {k: float(np.median([x[k] for x in res[v]])) for k in ("build", "add", "save")}
                line += (
                    f"  | loop thread: frames {m['build'] / n_frames * 1e6:.0f} us, add_frame "
                    f"{m['add'] / n_frames * 1e6:.0f} us per step, save_episode+close "
                    f"{m['save'] / args.episodes * 1e3:.1f} ms per episode"
                )
            print(line)
        cpu = {v: float(np.median([x["cpu"] for x in res[v]])) for v in variants}
        thr = {v: float(np.median([x["thread"] for x in res[v]])) for v in variants}
        print("  CPU time (median; less sensitive to other load on the machine than wall time):")
        for v in variants:
            print(
                f"    {v:<11} process {cpu[v]:6.2f} s (overhead {100 * (cpu[v] / cpu['baseline'] - 1):+6.1f} %), "
                f"loop thread {thr[v]:6.2f} s (overhead {100 * (thr[v] / thr['baseline'] - 1):+6.1f} %)"
            )
        print("  runs (s): " + "; ".join(f"{v}: " + ", ".join(f"{x['wall']:.2f}" for x in res[v]) for v in variants))
        env.close()

        # Part 1b: the product's own state-only collection loop (lerobot_dagger.rollout.run_episode: the expert
        # labels every state and acts, as when recording demonstrations), without vs with recording.
        from lerobot_dagger.config import ExpertSettings, SceneSettings
        from lerobot_dagger.rollout import run_episode
        from lerobot_dagger.strategies import BCConfig, make_strategy

        scene = SceneSettings(episode_length=args.steps)
        cenv, expert, strategy = scene.make_env(), ExpertSettings().make("transfer_cube"), make_strategy(BCConfig(), 0)

        def run_collect(name: str, episodes: int) -> float:
            rec = None
            if name != "baseline":
                rec = DaggerRecorder.create(tmp / f"c{name}_{time.time_ns()}", repo_id="local/bench", fps=50,
                                            features=feats, task="cube",
                                            writer=WriterOptions(background=(name != "sync"),
                                                                 durable=(name != "no_fsync")))
            t0 = time.perf_counter()
            for ep in range(episodes):
                result = run_episode(
                    cenv, 1000 + ep, strategy=strategy, expert=expert, features=feats if rec is not None else None
                )
                if rec is not None:
                    for frame in result.frames:
                        rec.add_frame(frame)
                    rec.save_episode(EpisodeMeta(round=0, strategy="bc", seed=1000 + ep, success=result.success))
            if rec is not None:
                rec.close()
            return time.perf_counter() - t0

        for name in variants:
            run_collect(name, 1)
        cres: dict[str, list[float]] = {v: [] for v in variants}
        for r in range(args.rounds):
            for name in variants[r % len(variants):] + variants[:r % len(variants)]:
                cres[name].append(run_collect(name, args.episodes))
        cmed = {v: float(np.median(cres[v])) for v in variants}
        print(
            f"collection loop (lerobot_dagger.rollout.run_episode, expert demonstrations, episodes end on success), "
            f"{args.episodes} episodes, {args.rounds} rounds (rotating order):"
        )
        for v in variants:
            print(
                f"  {v:<11} median {cmed[v]:6.2f} s  min {min(cres[v]):6.2f} s  "
                f"overhead {100 * (cmed[v] / cmed['baseline'] - 1):+6.1f} %"
            )

        # Part 1c: the commit itself, synchronous, with and without fsync (what `WriterOptions.durable` costs per
        # episode, free of the loop's load noise): the same recorded frames saved again and again, alternating.
        frames = run_episode(cenv, 999, strategy=strategy, expert=expert, features=feats).frames
        commit: dict[bool, list[float]] = {True: [], False: []}
        recs = {d: DaggerRecorder.create(tmp / f"commit_{d}", repo_id="local/bench", fps=50, features=feats,
                                         task="cube", writer=WriterOptions(background=False, durable=d))
                for d in (True, False)}
        for i in range(4 * args.episodes):
            durable = bool(i % 2)
            for frame in frames:
                recs[durable].add_frame(frame)
            t0 = time.perf_counter()
            recs[durable].save_episode(EpisodeMeta(round=0, strategy="bc", seed=i))
            commit[durable].append(time.perf_counter() - t0)
        for rec in recs.values():
            rec.close()
        print(f"commit of one {len(frames)}-frame episode (synchronous save_episode, {2 * args.episodes} each, "
              f"alternating): durable (fsync) median {np.median(commit[True]) * 1e3:.1f} ms, "
              f"not durable {np.median(commit[False]) * 1e3:.1f} ms")
        cenv.close()
        if args.video_frames <= 0:
            return

        cam_env = make_env(
            "transfer_cube", obs_type="pixels_agent_pos", cameras=["top"], observation_height=240, observation_width=320
        )
        obs, _ = cam_env.reset(seed=0)
        q0 = np.asarray(obs["agent_pos"], np.float32)
        imgs = []  # real, moving camera frames, rendered before the timed part
        for t in range(args.video_frames):
            imgs.append(np.array(obs["pixels"]["top"] if "pixels" in obs else obs["top"]))
            obs, *_ = cam_env.step(q0 + np.float32(0.3 * np.sin(t / 10)))
        vfeats = {**schema.observation_features(None, {"top": (240, 320)}), **schema.dagger_features()}
        print(f"video: {args.video_frames} frames of one 240x320 camera (real time = 50 fps)")
        for codec in [c for c in args.codecs.split(",") if c]:
            try:
                rec = DaggerRecorder.create(tmp / f"vid_{codec}", repo_id="local/bench", fps=50, features=vfeats,
                                            task="cube", writer=WriterOptions(background=False, vcodec=codec))
                t0 = time.perf_counter()
                for t in range(args.video_frames):
                    rec.add_frame({"observation.state": q0, "observation.images.top": imgs[t], **dagger_cols(q0, t)})
                t1 = time.perf_counter()
                rec.save_episode(EpisodeMeta())
                rec.close()
                t2 = time.perf_counter()
                size = sum(p.stat().st_size for p in (tmp / f"vid_{codec}/videos").rglob("*.mp4"))
                print(
                    f"  {codec:<10} save+encode {t2 - t1:6.2f} s = {args.video_frames / (t2 - t1):6.1f} fps "
                    f"(buffering {1e3 * (t1 - t0) / args.video_frames:.1f} ms/frame), mp4 {size / 1e3:.0f} kB"
                )
            except Exception as e:  # noqa: BLE001  (report codecs this FFmpeg build lacks, keep going)
                print(f"  {codec:<10} failed: {e!r}"[:200])
        img_feats = {
            **schema.observation_features(None, {"top": (240, 320)}, use_videos=False),
            **schema.dagger_features(),
        }
        rec = DaggerRecorder.create(tmp / "img", repo_id="local/bench", fps=50, features=img_feats, task="cube",
                                    use_videos=False, writer=WriterOptions(background=False))
        t1 = time.perf_counter()
        for t in range(args.video_frames):
            rec.add_frame({"observation.state": q0, "observation.images.top": imgs[t], **dagger_cols(q0, t)})
        rec.save_episode(EpisodeMeta())
        rec.close()
        t2 = time.perf_counter()
        print(
            f"  {'png-image':<10} save {t2 - t1:6.2f} s = {args.video_frames / (t2 - t1):6.1f} fps (use_videos=False)"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
