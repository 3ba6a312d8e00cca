"""A policy's open-loop error on the expert's trajectories: the episodes it was trained on against held-out ones.

A BC policy that fails in closed loop may fit badly everywhere (more training or capacity would help) or fit its
demonstrations and miss between them (the object poses the demos did not cover; more data, or a representation that
generalises over poses, would help). Success rates do not tell the two apart; this does.

What it does:
  1. re-makes each training episode: the preset's expert (`collection.expert`) from `reset(seed)` with the seeds of
     the dataset's episodes (`--rounds`, default all), `collection.post_success_steps` past the first success, as
     collection recorded them; each re-made episode is checked against the dataset's `action` column (refused with
     the episode named if it differs by more than 1e-4, e.g. a dataset recorded with other expert settings);
  2. runs the same expert on `--heldout` held-out seeds (`eval_seeds(seed, n)`, the evaluation's seeds);
  3. at every state of both sets, predicts the policy's chunk (deterministic, C = `chunk_size` actions) and compares
     it with the expert's next C executed actions (fewer at the episode's end): mean |policy − expert| divided by
     the policy's own action std (its normalization stats: the units of ACT's L1 loss).
Printed: the mean error on training and held-out states and their ratio, the same per action group (each arm's
joints and gripper) and per expert phase of each arm. `--out F.json` writes them.

Usage:
    MUJOCO_GL=egl python benchmarks/generalization_gap.py --config_path configs/insertion_cpu.yaml \\
        --checkpoint RUN/checkpoints/030000/pretrained_model --dataset DEMOS_ROOT [--rounds 0] [--heldout 20]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def expert_episode(env, expert, runner, seed: int, post_success_steps: int):
    """The expert from `reset(seed)`: (policy input frames batched (T, ...), (T, 14) executed actions, T phases)."""
    obs, _ = env.reset(seed=seed)
    state = env.unwrapped.get_state
    frames, actions, phases, success_at = [], [], [], None
    for t in range(env.spec.max_episode_steps):
        st = state()
        phase = expert.phase(st)
        action = expert.act(st)
        frames.append(runner.frames(obs))
        actions.append(action)
        phases.append((phase.left.name, phase.right.name))
        obs, _, _, _, info = env.step(action)
        if success_at is None and info["is_success"]:
            success_at = t
        if success_at is not None and t >= success_at + post_success_steps:
            break
    batch = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    return batch, np.asarray(actions, dtype=np.float64), phases


def chunk_errors(runner, batch: dict, actions: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(T, 14): per state, mean over the chunk of |predicted − executed| / std per action dimension."""
    n = len(actions)
    chunk = runner.chunks(runner.windows(batch, np.zeros(n, np.int64)))  # one episode's frames
    out = np.empty((n, actions.shape[1]))
    for t in range(n):
        k = min(chunk.shape[1], n - t)
        out[t] = (np.abs(chunk[t, :k] - actions[t : t + k]) / std).mean(0)
    return out


def summary(errors: list[np.ndarray], phases: list[tuple[str, str]]) -> dict:
    """Mean error overall, per action group and per phase of each arm (with the number of states)."""
    from lerobot_dagger.schema import ACTION_GROUPS

    e = np.concatenate(errors)
    out = {"states": len(e), "error": float(e.mean()),
           "groups": {g: float(e[:, s].mean()) for g, s in ACTION_GROUPS.items()}, "phases": {}}
    for i, arm in enumerate(("left", "right")):
        names = np.array([p[i] for p in phases])
        out["phases"][arm] = {n: [int((names == n).sum()), float(e[names == n].mean())] for n in sorted(set(names))}
    return out


def dataset_actions(root: Path, episodes: list[int]) -> dict[int, np.ndarray]:
    """episode_index → (T, 14) recorded actions."""
    from lerobot_dagger.gating.frames import read_frames

    frame = read_frames(root, episodes, ["action"])
    return {int(k): np.stack(g["action"].to_numpy()) for k, g in frame.groupby("episode_index")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config_path", type=Path, required=True, help="the RunConfig preset the policy was trained with")
    ap.add_argument("--checkpoint", required=True, help="a pretrained_model folder (or a run / step holding one)")
    ap.add_argument("--dataset", type=Path, required=True, help="the dataset the checkpoint was trained on")
    ap.add_argument("--rounds", nargs="+", type=int, default=None, help="its rounds the checkpoint saw (default all)")
    ap.add_argument("--heldout", type=int, default=20, help="held-out expert episodes")
    ap.add_argument("--overrides", action="append", default=[], help="one draccus override of the preset per use")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--out", type=Path, default=None, help="write the summary as JSON here")
    args = ap.parse_args(argv)
    if args.heldout < 1:
        ap.error(f"--heldout must be >= 1; got {args.heldout}")

    import torch

    from lerobot_dagger.evaluate import eval_seeds
    from lerobot_dagger.loop import load_config
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.provenance import read_episode_table

    torch.set_num_threads(args.threads)
    cfg = load_config(args.config_path, args.overrides)
    try:  # a missing dataset or checkpoint: one line naming it, nothing run
        table = read_episode_table(args.dataset)
        runner = PolicyRunner(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        ap.error(str(e))
    if args.rounds is not None:
        unknown = sorted(set(args.rounds) - set(table["dagger_round"].tolist()))
        if unknown:
            ap.error(f"--rounds {unknown} not in {args.dataset} (its rounds: {sorted(set(table['dagger_round']))})")
        table = table[table["dagger_round"].isin(args.rounds)]
    std = runner.action_std
    env = cfg.scene.make_env()
    expert = cfg.collection.expert.make(cfg.scene.task)
    recorded = dataset_actions(args.dataset, [int(e) for e in table["episode_index"]])
    sets = {"train": [(int(r.episode_index), int(r.seed)) for r in table.itertuples()],
            "heldout": [(None, s) for s in eval_seeds(cfg.seed, args.heldout)]}
    result = {}
    for name, episodes in sets.items():
        errors, phases = [], []
        for episode_index, seed in episodes:
            batch, actions, ph = expert_episode(env, expert, runner, seed, cfg.collection.post_success_steps)
            if episode_index is not None:
                rec = recorded[episode_index]
                if rec.shape != actions.shape or np.abs(rec - actions).max() > 1e-4:
                    raise SystemExit(f"episode {episode_index} (seed {seed}) re-made by the preset's expert differs "
                                     f"from {args.dataset}: recorded {rec.shape}, re-made {actions.shape}; expected "
                                     f"the dataset's own collection settings (--config_path / --overrides)")
            errors.append(chunk_errors(runner, batch, actions, std))
            phases.extend(ph)
        result[name] = summary(errors, phases) | {"episodes": len(episodes)}
    env.close()
    train, held = result["train"], result["heldout"]
    print(f"open-loop chunk error (|policy - expert| / action std, chunk {runner.policy.config.chunk_size}), "
          f"checkpoint {args.checkpoint}: {train['episodes']} training episodes ({train['states']} states) of "
          f"{args.dataset}, {held['episodes']} held-out expert episodes ({held['states']} states), "
          f"eval_seeds({cfg.seed}, {args.heldout})")
    print(f"{'':<22}{'train':>8}{'heldout':>9}{'ratio':>7}")
    rows = [("all", train["error"], held["error"])]
    rows += [(g, train["groups"][g], held["groups"][g]) for g in train["groups"]]
    for arm in ("left", "right"):
        for ph, (n, e) in held["phases"][arm].items():
            tr = train["phases"][arm].get(ph)
            rows.append((f"{arm} {ph} ({n})", tr[1] if tr else float("nan"), e))
    for label, a, b in rows:
        print(f"{label:<22}{a:>8.4f}{b:>9.4f}{b / a if a > 0 else float('nan'):>7.2f}")
    if args.out:
        args.out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "dataset": str(args.dataset)} | result,
                                       indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
