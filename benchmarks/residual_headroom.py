"""What a residual head on a given base could reach at best: the base corrected by the expert's exact label.

A residual head learns `label − base` from corrections; this benchmark replaces the learned head with the expert
itself (queried at the state the composite is in), so the success it measures bounds every head of that kind on
that base, and the differences between its rows say which part of the residual's design costs success:

  base                        the base alone, executing its own chunk schedule (`n_action_steps`);
  base, re-planning every H   the base re-planned every H steps, the composite's schedule (a zero head);
  + push                      per step, clip(π* − base, cr_dagger's push bound): the correction CR-DAgger's
                              simulated operator records, applied at every step instead of when its gate engages;
  + capped                    per step, max_residual · tanh((π* − base) / max_residual): the head's own cap;
  + capped, re-planning       the same on the composite's schedule;
  + capped, held              the capped correction computed at each H-step chunk's first state and held for the
                              chunk (an open-loop head that predicts from the chunk's first observation);
  + half capped, re-planning  half the capped correction (a head of the right direction and half the size);
  + capped, arms only         per step, the capped correction on the arm joints, the grippers left to the base;
  + capped, grippers only     per step, the capped correction on the two grippers, the joints left to the base
                              (which part of the action carries the headroom).

H (`n_action_steps`) and max_residual are the run's residual head settings (`train.residual`), the push bound its
`cr_dagger` strategy's (`CRDAggerConfig`'s defaults for a run of another strategy). Success is over
`--eval-episodes` held-out seeds of the run's seed (`eval_seeds`, Wilson 95% intervals), each episode until
success or the scene's episode length.

Writes `<out>/residual_headroom_<N>.jsonl` (one row per variant) and a bar chart beside it; the re-planning copy of
the base goes in `<run>/base_replan`.

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/residual_headroom.py \
        --run outputs/study/runs/transfer_cube/residual/seed1 --eval-episodes 100
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

sys.path.insert(0, str(Path(__file__).parent))
from residual import replanning_copy, success_bars  # noqa: E402  (a sibling benchmark's helpers)

# name → (re-plan every H, correction kind, held for the chunk, the dimensions corrected: None = all)
VARIANTS = {
    "base": (False, None, False, None),
    "base, re-planning every H": (True, None, False, None),
    "+ push": (False, "push", False, None),
    "+ capped": (False, "capped", False, None),
    "+ capped, re-planning": (True, "capped", False, None),
    "+ capped, held": (True, "capped", True, None),
    "+ half capped, re-planning": (True, "half", False, None),
    "+ capped, arms only": (False, "capped", False, "arms"),
    "+ capped, grippers only": (False, "capped", False, "grippers"),
}


def correction(kind: str, label, action, bound, cap: float, dims: str | None = None):
    """(14,) the oracle head's output at one state: `label` the expert's action, `action` the base's; `dims`
    "arms" / "grippers" zeroes it on the other part of the action (None: every dimension)."""
    import numpy as np

    from lerobot_dagger.schema import ARM_JOINT_DIMS, GRIPPER_DIMS

    delta = np.asarray(label, dtype=np.float64) - np.asarray(action, dtype=np.float64)
    if kind == "push":
        out = np.clip(delta, -bound, bound)
    else:
        capped = cap * np.tanh(delta / cap)
        out = capped if kind == "capped" else 0.5 * capped
    if dims is not None:
        out[list(GRIPPER_DIMS if dims == "arms" else ARM_JOINT_DIMS)] = 0.0
    return out


def success_rate(runner, env, expert, seeds, kind, held: bool, dims: str | None, horizon: int, bound, cap: float,
                 episode_length: int, desc: str) -> int:
    """Successes of the base `runner` plus the oracle correction `kind` (None: none) over `seeds`."""
    import numpy as np
    from tqdm import tqdm

    sim, successes = env.unwrapped, 0
    for seed in tqdm(seeds, desc=desc, unit="ep"):
        obs, info = env.reset(seed=seed)
        runner.reset()
        expert.reset(seed=seed)
        kept = None
        for t in range(episode_length):
            action = runner.act(obs)
            if kind is not None:
                if not held or t % horizon == 0:
                    kept = correction(kind, expert.act(sim.get_state()), action, bound, cap, dims)
                action = (action + kept).astype(np.float32)
            obs, _, _, truncated, info = env.step(action)
            if info["is_success"] or truncated:
                break
        successes += bool(info["is_success"])
    return successes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a loop run folder: its config and round 0's base")
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None, help="default: the run folder")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = ap.parse_args(argv)

    import torch

    from lerobot_dagger.evaluate import eval_seeds, wilson_interval
    from lerobot_dagger.loop import load_config, read_progress
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.strategies.cr_dagger import CRDAggerConfig

    if args.eval_episodes < 1:
        raise SystemExit(f"--eval-episodes={args.eval_episodes} is invalid; expected an integer >= 1")
    base = read_progress(args.run).get("checkpoints", {}).get("0")
    if not (args.run / "config.json").is_file() or base is None:
        raise SystemExit(f"--run={args.run} is not a loop run with a finished round 0 (expected its config.json and a "
                         f"round-0 checkpoint in progress.json)")
    torch.set_num_threads(args.threads)
    cfg = load_config(args.run / "config.json")
    out = args.out or args.run
    out.mkdir(parents=True, exist_ok=True)
    horizon, cap = cfg.train.residual.n_action_steps, cfg.train.residual.max_residual
    bound = (cfg.strategy if isinstance(cfg.strategy, CRDAggerConfig) else CRDAggerConfig()).push_bound()
    runners = {False: PolicyRunner(base), True: PolicyRunner(replanning_copy(base, horizon, args.run / "base_replan"))}
    env, expert = cfg.scene.make_env(), cfg.collection.expert.make(cfg.scene.task)
    seeds = eval_seeds(cfg.seed, args.eval_episodes)

    rows = []
    for name, (replan, kind, held, dims) in VARIANTS.items():
        k = success_rate(runners[replan], env, expert, seeds, kind, held, dims, horizon, bound, cap,
                         cfg.scene.episode_length, name)
        low, high = wilson_interval(k, len(seeds))
        rows.append({"variant": name, "successes": k, "n_eval_episodes": len(seeds), "success_rate": k / len(seeds),
                     "success_ci_low": low, "success_ci_high": high, "base": base, "horizon": horizon,
                     "max_residual": cap, "push_bound": bound.tolist()})
    env.close()
    path = out / f"residual_headroom_{args.eval_episodes}.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))

    print(f"base {base}; task {cfg.scene.task}; H={horizon}, max_residual={cap}, push bound "
          f"{bound.max():.2f} / {bound.min():.2f} (gripper / joint); success on eval_seeds({cfg.seed}, "
          f"{args.eval_episodes}), Wilson 95% intervals; torch threads {args.threads}")
    for r in rows:
        print(f"{r['variant']:<30}{r['success_rate']:>7.2f}   [{r['success_ci_low']:.2f}, {r['success_ci_high']:.2f}]")
    print(f"results: {path}; plot: {plot(rows, path.with_suffix('.png'), args.run)}")
    return 0


def plot(rows: list[dict], png: Path, run: Path) -> Path:
    """Success with its Wilson interval per variant, as a bar chart."""
    return success_bars([r["variant"] for r in rows], rows, png, ["#999", "#bbb"] + ["#55a868"] * (len(rows) - 2),
                        f"success ({rows[0]['n_eval_episodes']} held-out seeds)",
                        f"oracle residuals on the base of {run}")


if __name__ == "__main__":
    raise SystemExit(main())
