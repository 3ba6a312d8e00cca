"""One trained ACT checkpoint executed with other action horizons: `n_action_steps` and temporal ensembling.

ACT predicts a chunk of `chunk_size` actions and executes the first `n_action_steps` of it open loop before it
predicts again (or, with `temporal_ensemble_coeff`, predicts every step and averages the overlapping chunks with
weights exp(-coeff · i), i = 0 for the oldest prediction; LeRobot's `ACTTemporalEnsembler`). Both are inference
settings of the same weights, so one training answers how much the horizon matters. For each setting the
checkpoint's `pretrained_model` is copied with only those two fields of its `config.json` changed and evaluated
with `lerobot_dagger.evaluate` on the same held-out seeds (`eval_seeds(seed, episodes)`, Wilson 95% intervals).

Usage:
    MUJOCO_GL=egl python benchmarks/execution_horizon.py --checkpoint RUN/checkpoints/030000/pretrained_model \
        --task insertion --n_action_steps 1 5 10 20 --temporal_ensemble 0.01 [--episodes 200] [--out F.jsonl]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from lerobot_dagger.config import EvalSettings, SceneSettings
from lerobot_dagger.evaluate import evaluate


def with_horizon(src: Path, dst: Path, n_action_steps: int, temporal_ensemble_coeff: float | None) -> Path:
    """A copy of the `pretrained_model` folder `src` at `dst` executing `n_action_steps` per chunk (1 with
    ensembling); raises ValueError for a horizon outside [1, chunk_size]."""
    config = json.loads((src / "config.json").read_text())
    if not 1 <= n_action_steps <= config["chunk_size"]:
        raise ValueError(f"n_action_steps={n_action_steps} is invalid; expected 1..chunk_size={config['chunk_size']}")
    shutil.copytree(src, dst)
    config |= {"n_action_steps": n_action_steps, "temporal_ensemble_coeff": temporal_ensemble_coeff}
    (dst / "config.json").write_text(json.dumps(config, indent=2))
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="an ACT pretrained_model folder")
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--n_action_steps", type=int, nargs="*", default=[1, 5, 10, 20])
    ap.add_argument("--temporal_ensemble", type=float, nargs="*", default=[0.01], metavar="COEFF",
                    help="temporal-ensembling coefficients, each run with n_action_steps=1")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--episode_length", type=int, default=400, help="control steps per episode (the runs' budget)")
    ap.add_argument("--seed", type=int, default=0, help="base of the held-out seeds")
    ap.add_argument("--num_envs", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: fastest on a shared machine)")
    ap.add_argument("--out", type=Path, default=None, help="also write one JSON line per setting here")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    trained = json.loads((args.checkpoint / "config.json").read_text())
    settings = [(n, None) for n in args.n_action_steps] + [(1, c) for c in args.temporal_ensemble]
    scene = SceneSettings(task=args.task, episode_length=args.episode_length)
    print(f"checkpoint {args.checkpoint} (chunk_size {trained['chunk_size']}, trained with n_action_steps "
          f"{trained['n_action_steps']}); {args.task}, eval_seeds({args.seed}, {args.episodes}), Wilson 95%")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (n, coeff) in enumerate(settings):
            ckpt = with_horizon(args.checkpoint, Path(tmp) / f"setting_{i}", n, coeff)
            t0 = time.perf_counter()
            ev = evaluate(str(ckpt), scene, EvalSettings(episodes=args.episodes, num_envs=args.num_envs),
                          seed=args.seed)
            row = {"n_action_steps": n, "temporal_ensemble_coeff": coeff, **ev.as_dict(),
                   "seconds": round(time.perf_counter() - t0, 1)}
            rows.append(row)
            print(f"n_action_steps {n:>3}  ensemble {coeff!s:>6}: {ev.successes}/{ev.n_episodes} = "
                  f"{ev.success_rate:.1%} [{ev.ci_low:.1%}, {ev.ci_high:.1%}], mean max reward stage "
                  f"{ev.mean_max_reward_stage:.2f}, {row['seconds']:.0f} s", flush=True)
    if args.out is not None:
        args.out.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
