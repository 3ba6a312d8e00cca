"""Where a gated run's expert held control: the learner's discrepancy there against the thresholds it was held to.

A gated strategy hands control back when the learner's action at the state comes close enough to the expert's
(`lazy_dagger`: ‖π(s) − a*‖ < τ_auto). Its thresholds are fit on the aggregate's labelled frames, which the
policy was trained on; the states it meets under supervision are not. This reads one round of a run and prints
both distributions side by side.

What it does, for round R of `--run` (a `lerobot-dagger run` output folder):
  1. loads the checkpoint that collected round R (round R − 1's) and the thresholds in force (the round's episode
     table, `strategy_params.thresholds`);
  2. at every frame of rounds < R with an expert label (the frames that checkpoint was trained on) and every frame
     of round R, predicts the learner's fresh action (the first action of a chunk planned at the frame's
     observation, what the gates compare) and takes its L2 distance to the expert's action (`expert_action`;
     `action` on demonstration frames), as `strategies.base.action_discrepancy`;
  3. with a cross-fitted gate (`--strategy.cross_fit.folds`), the same at the training frames by the fold policy
     that did not train on each frame's episode (what the thresholds were fit on);
  4. prints the quantiles (10/50/90%) of that distance on the training frames, on round R's frames where the expert
     was in control and where the learner was, the share of the training frames and of the learner's own frames
     above each threshold, each action group's share of the squared distance on the learner's own frames above
     `thresholds["discrepancy"]` (which part of the action it gets wrong there), per gripper the share of labels
     that command it closed (opening < 0.5) among the training labels and among round R's new labels, the share
     that open a gripper the state has closed (`CLOSED_STATE`: re-opening for another grasp, or dropping), and the
     round's takeovers (count, median length, how many hold a label commanding a gripper closed);
  5. per gripper, the learner's errors in round R under its own control (its executed proposal off the expert's
     label by > 0.5 for 3 steps in a row: a gripper on the wrong side, e.g. a premature close) and how many of them
     a takeover began within 20 steps of: whether the gate catches what the learner gets wrong.

Usage:
    MUJOCO_GL=egl python benchmarks/supervision_gap.py --run RUN [--round 1]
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


def runs(flags: np.ndarray, episodes: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of each run of True in `flags` ((N,) bool, frame order), never spanning two episodes
    (`episodes`, (N,))."""
    f = np.asarray(flags, bool)
    if not f.size:
        return []
    new_episode = np.r_[True, episodes[1:] != episodes[:-1]]
    starts = np.flatnonzero(f & (new_episode | ~np.r_[False, f[:-1]]))
    ends = np.flatnonzero(f & np.r_[~f[1:] | new_episode[1:], True]) + 1
    return list(zip(starts.tolist(), (ends - starts).tolist(), strict=True))


# A gripper's observed opening below this is closed (on the cube it stays at 0.6-0.7, open it is 0.9-0.98).
CLOSED_STATE = 0.75


def gripper_errors(wrong: np.ndarray, learner: np.ndarray, onset: np.ndarray, episodes: np.ndarray, *,
                   steps: int = 3, within: int = 20) -> tuple[int, int]:
    """(errors, caught): runs of `steps`+ frames in a row, in one episode, that are `wrong` under the learner's
    control (`learner`), and those with a takeover `onset` in the same episode within `within` frames of the run's
    first frame. All (N,) arrays in frame order."""
    onsets = np.flatnonzero(onset)
    errors = caught = 0
    for start, n in runs(wrong & learner, episodes):
        if n >= steps:
            errors += 1
            near = onsets[(onsets >= start) & (onsets <= start + within)]
            caught += bool((episodes[near] == episodes[start]).any())
    return errors, caught


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a lerobot-dagger run folder")
    ap.add_argument("--round", type=int, default=1, help="the round whose collection to read (>= 1)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)

    import torch

    from lerobot_dagger.gating.bundle import GateBundle
    from lerobot_dagger.gating.frames import first_actions, heldout_proposals, read_frames
    from lerobot_dagger.loop import read_progress
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.provenance import read_episode_table
    from lerobot_dagger.schema import ACTION_GROUPS, GRIPPER_DIMS, MOTOR_NAMES, ControlSource

    if not (args.run / "progress.json").is_file():
        ap.error(f"--run {args.run}: not a lerobot-dagger run folder (no progress.json)")
    torch.set_num_threads(args.threads)
    progress = read_progress(args.run)
    checkpoints = progress["checkpoints"]
    table = read_episode_table(args.run / "dataset")
    rounds = sorted(set(table["dagger_round"].tolist()))
    if args.round < 1 or args.round not in rounds or str(args.round - 1) not in checkpoints:
        ap.error(f"--round {args.round}: expected a collected round >= 1 of {args.run} whose previous round has a "
                 f"checkpoint (rounds {rounds}, checkpoints {sorted(checkpoints)})")
    params = json.loads(table.loc[table["dagger_round"] == args.round, "strategy_params"].iloc[0])
    thresholds = params.get("thresholds", {})
    runner = PolicyRunner(checkpoints[str(args.round - 1)])
    episodes = [int(e) for e in table.loc[table["dagger_round"] <= args.round, "episode_index"]]
    frames = read_frames(args.run / "dataset", episodes, [*runner.input_keys, "expert_action", "action",
                                                           "policy_action", "dagger_round", "control_source",
                                                           "expert_labeled"])

    obs = runner.windows({k: np.stack(frames[k].to_numpy()).astype(np.float32) for k in runner.input_keys},
                         frames["episode_index"].to_numpy())
    fresh = first_actions(runner, obs)
    gate = progress.get("gates", {}).get(str(args.round - 1))
    folds = GateBundle.load(gate).folds if gate else []
    heldout = None
    if folds:
        heldout = heldout_proposals([PolicyRunner(c) for c in folds], obs, frames["episode_index"].to_numpy())
    expert = np.stack(frames["expert_action"].to_numpy()).astype(np.float64)
    label = np.stack(frames["action"].to_numpy()).astype(np.float64)
    expert = np.where(np.isnan(expert), label, expert)  # demonstrations: the label is the expert's action
    gap = np.linalg.norm(fresh - expert, axis=1)
    rnd = frames["dagger_round"].to_numpy().reshape(-1)
    source = frames["control_source"].to_numpy().reshape(-1)
    labeled = frames["expert_labeled"].to_numpy().reshape(-1).astype(bool)
    train = (rnd < args.round) & labeled
    sets = {"training frames (rounds < R, labelled)": train,
            "round R, expert in control": (rnd == args.round) & (source == int(ControlSource.EXPERT)),
            "round R, learner in control": (rnd == args.round) & (source == int(ControlSource.POLICY))}
    print(f"learner {checkpoints[str(args.round - 1)]} on {args.run} round {args.round} "
          f"({params.get('type')}); L2 of fresh action - expert action over the 14 action dims")
    print(f"thresholds in force: {json.dumps({k: round(v, 4) for k, v in thresholds.items()})}")
    result = {"run": str(args.run), "round": args.round, "thresholds": thresholds, "sets": {}}
    gaps = dict.fromkeys(sets, gap)
    if heldout is not None:
        name = f"training frames, held-out ({len(folds)} folds)"
        sets[name], gaps[name] = train, np.linalg.norm(heldout - expert, axis=1)
    print(f"{'frames':<42}{'n':>7}{'q10':>8}{'q50':>8}{'q90':>8}")
    for name, mask in sets.items():
        if mask.any():
            q = np.quantile(gaps[name][mask], [0.1, 0.5, 0.9])
            result["sets"][name] = {"frames": int(mask.sum()), "quantiles": q.tolist()}
            print(f"{name:<42}{int(mask.sum()):>7}{q[0]:>8.4f}{q[1]:>8.4f}{q[2]:>8.4f}")
    learner = sets["round R, learner in control"]
    for name, value in thresholds.items():  # a supervised frame is >= the hand-back threshold by construction
        line = f"{name} = {value:.4f}: above {np.mean(gap[train] > value):.1%} of the training frames"
        if learner.any():
            line += f", {np.mean(gap[learner] > value):.1%} of the learner's own frames"
        print(line)
    wrong = learner & (gap > thresholds.get("discrepancy", np.inf))
    if wrong.any():
        squared = ((fresh - expert)[wrong] ** 2).sum(axis=0)
        shares = {g: float(squared[s].sum() / squared.sum()) for g, s in ACTION_GROUPS.items()}
        result["wrong_learner_frames"] = {"frames": int(wrong.sum()), "shares": shares}
        print(f"learner's own frames above discrepancy ({int(wrong.sum())}), share of the squared distance: "
              + ", ".join(f"{g} {v:.0%}" for g, v in shares.items()))
    new_labels = (rnd == args.round) & labeled
    closed = {MOTOR_NAMES[g]: [float(np.mean(expert[m, g] < 0.5)) if m.any() else float("nan")
                               for m in (train, new_labels)] for g in GRIPPER_DIMS}
    result["closed_label_share"] = closed
    print(f"labels commanding a gripper closed (training / round R's {int(new_labels.sum())} new): "
          + ", ".join(f"{name} {a:.0%} / {b:.0%}" for name, (a, b) in closed.items()))
    if "observation.state" in frames:  # the state's gripper openings sit at the action's gripper dims
        state = np.stack(frames["observation.state"].to_numpy()).astype(np.float64)
        reopen = {MOTOR_NAMES[g]: [float(np.mean((state[m, g] < CLOSED_STATE) & (expert[m, g] > 0.5)))
                                   if m.any() else float("nan") for m in (train, new_labels)] for g in GRIPPER_DIMS}
        result["reopen_label_share"] = reopen
        print(f"labels opening a gripper the state has closed (observed opening < {CLOSED_STATE}; training / round "
              f"R's new): " + ", ".join(f"{name} {a:.1%} / {b:.1%}" for name, (a, b) in reopen.items()))
    this = rnd == args.round
    ep = frames["episode_index"].to_numpy()[this]
    under_expert = source[this] == int(ControlSource.EXPERT)
    expert_runs = runs(under_expert, ep)
    takeovers = [n for _, n in expert_runs]
    onset = np.zeros(len(ep), bool)
    onset[[start for start, _ in expert_runs]] = True
    closing_label = (expert[this][:, GRIPPER_DIMS] < 0.5).any(axis=1)
    with_close = sum(bool(closing_label[start:start + n].any()) for start, n in expert_runs)
    result["takeovers_with_closing_label"] = with_close
    if takeovers:
        print(f"takeovers: {len(takeovers)} in {int((table['dagger_round'] == args.round).sum())} episodes, "
              f"median {int(np.median(takeovers))} steps, longest {max(takeovers)}; {with_close} hold a label "
              f"commanding a gripper closed")
    result["takeovers"] = takeovers
    proposal = np.stack(frames["policy_action"].to_numpy()).astype(np.float64)[this]
    on_learner = source[this] == int(ControlSource.POLICY)
    result["gripper_errors"] = {}
    for g in GRIPPER_DIMS:
        errors, caught = gripper_errors(np.abs(proposal[:, g] - expert[this][:, g]) > 0.5, on_learner, onset, ep)
        result["gripper_errors"][MOTOR_NAMES[g]] = {"errors": errors, "caught": caught}
        print(f"{MOTOR_NAMES[g]} errors under the learner (> 0.5 off the label for 3 steps): {errors}, "
              f"a takeover within 20 steps of {caught}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
