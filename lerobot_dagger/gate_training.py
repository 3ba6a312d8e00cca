"""A round's gate: after the round's policy is trained, fit the gated strategy's gate on the aggregate and save it.

`fit_round_gate` (called by the loop for gated strategies) trains the ensemble's extra members when the doubt
estimator is an ensemble (LeRobot's trainer, bootstrap resamples of the episodes, one seed each; warm-started from
the previous round's members like the policy) and, with cross-fitting, the fold policies (each on the episodes
outside its fold, warm-started from the previous round's fold policy), computes the new policy's proposals and
doubts (and the fold policies' held-out proposals) on every frame of rounds 0..r (`gating.frames`), lets the
strategy fit its thresholds and networks (`GatedConfig.fit_gate`) and saves the bundle to
`<round's train dir>/gate/`. A run forked from another's round 0 (`round0_from`) takes its round-0 extra
policies from that run's `train/round_00/extras/`, where the first fork that needs one trains it (forks of one
round 0 differ in their strategy, not in these policies: each is keyed by the content hash of what it is trained
from, `extra_key`). `gate_metrics` reads a collected round's gate numbers off the
dataset: steps gated, switches, and the gate score's accuracy / AUROC against the states the learner got wrong.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.checkpoints import checkpoint_hash
from lerobot_dagger.config import TrainSettings
from lerobot_dagger.dataset_lock import waiting_lock
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.doubt import DoubtEstimator
from lerobot_dagger.gating.frames import fold_of, load_frame_set, read_frames
from lerobot_dagger.gating.thresholds import accuracy, auroc
from lerobot_dagger.policy_runner import PolicyRunner
from lerobot_dagger.provenance import atomic_write_bytes, read_episode_table
from lerobot_dagger.strategies.gated import GatedConfig
from lerobot_dagger.training import train_policy, training_episodes

logger = logging.getLogger(__name__)

GATE_DIR = "gate"
#: The folder of a round-0 source run's `train/round_00/` that holds the extra policies its forks share
SHARED_EXTRAS = "extras"
#: In a shared extras folder, the file a completed extra policy's folder holds: its key and checkpoint
EXTRA_JSON = "extra.json"


def bootstrap_weights(episodes: list[int], seed: int) -> dict[int, float]:
    """Episode → count in one bootstrap resample (len(episodes) draws with replacement, from `seed`)."""
    draws = np.random.default_rng(seed).choice(np.asarray(episodes), size=len(episodes), replace=True)
    values, counts = np.unique(draws, return_counts=True)
    return {int(v): float(c) for v, c in zip(values, counts, strict=True)}


def _previous(previous_gate: str | None, settings: TrainSettings, kind: str) -> list[str]:
    """The previous round's extra policies of `kind` ("members" / "folds") to warm-start from ("finetune" only)."""
    return getattr(GateBundle.load(previous_gate), kind) if previous_gate and settings.mode == "finetune" else []


def extra_key(*, dataset_root: Path, weights: dict[int, float], settings: TrainSettings, seed: int,
              init_from: str | None, policy, rounds: list[int]) -> str:
    """Content hash "sha256:<hex>" of everything an extra policy's training reads: the episode table's rows of the
    episodes it trains on, their weights, the policy config, the train settings, the seed, the rounds and the
    weights it starts from."""
    import draccus

    table = read_episode_table(dataset_root)
    rows = table[table["episode_index"].isin(list(weights))]
    with draccus.config_type("json"):
        configs = json.dumps([draccus.encode(policy), draccus.encode(settings)], default=str, sort_keys=True)
    doc = {"episodes": rows.to_json(orient="records", default_handler=str), "weights": sorted(weights.items()),
           "configs": configs, "seed": seed, "rounds": list(rounds),
           "init_from": checkpoint_hash(init_from) if init_from else None}
    return "sha256:" + hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _train_extra(out: Path, init_from: str | None, weights: dict[int, float], *, dataset_root: Path,
                 settings: TrainSettings, seed: int, shared: Path | None = None, **training) -> str:
    """One of a gate's extra policies, trained into `out` (a folder a kill left half-written is retrained).

    With `shared` (a folder several runs read), the policy is taken from `shared/<key>/` when one trained from the
    same inputs is complete there (`extra_key`), else trained there first (one process at a time per key; a second
    waits), then copied into `out`, so that the run keeps its own copy."""
    if out.exists():
        shutil.rmtree(out)
    if shared is None:
        result = train_policy(dataset_root, output_dir=out, settings=settings, init_from=init_from, seed=seed,
                              episode_weights=weights, **training)
        return str(result.checkpoint_dir)
    key = extra_key(dataset_root=dataset_root, weights=weights, settings=settings, seed=seed, init_from=init_from,
                    policy=training["policy"], rounds=training["rounds"])
    cached = Path(shared) / key.removeprefix("sha256:")[:16]
    with waiting_lock(cached):
        if not (cached / EXTRA_JSON).is_file():
            if cached.exists():  # a kill during its training
                shutil.rmtree(cached)
            result = train_policy(dataset_root, output_dir=cached, settings=settings, init_from=init_from,
                                  seed=seed, episode_weights=weights, **training)
            atomic_write_bytes(cached / EXTRA_JSON, json.dumps(
                {"key": key, "checkpoint": os.path.relpath(result.checkpoint_dir, cached)}).encode(), durable=True)
        else:
            logger.info("extra policy %s: trained by an earlier fork, copied from %s", out.name, cached)
        checkpoint = json.loads((cached / EXTRA_JSON).read_text())["checkpoint"]
        staging = out.with_name(f".{out.name}.copy")
        if staging.exists():
            shutil.rmtree(staging)
        shutil.copytree(cached, staging, symlinks=True, ignore=shutil.ignore_patterns(EXTRA_JSON))
    staging.rename(out)
    return str(out / checkpoint)


def train_members(strategy: GatedConfig, *, dataset_root: Path, train_dir: Path, policy, settings: TrainSettings,
                  rounds: list[int], repo_id: str, seed: int, previous_gate: str | None,
                  shared: Path | None = None) -> list[str]:
    """Checkpoints of the ensemble's members 1..K−1 of this round (member 0 is the round's policy)."""
    episodes = training_episodes(dataset_root, rounds)
    previous = _previous(previous_gate, settings, "members")
    members = []
    for k in range(1, strategy.doubt_settings.members):
        member_seed = seed * 1000 + k
        members.append(_train_extra(
            train_dir / "members" / f"member_{k:02d}", previous[k - 1] if len(previous) >= k else None,
            bootstrap_weights(episodes, member_seed), dataset_root=dataset_root, settings=settings, seed=member_seed,
            shared=shared, policy=policy, rounds=rounds, repo_id=repo_id))
    return members


def train_folds(strategy: GatedConfig, *, dataset_root: Path, train_dir: Path, policy, settings: TrainSettings,
                rounds: list[int], repo_id: str, seed: int, previous_gate: str | None,
                shared: Path | None = None) -> list[str]:
    """Checkpoints of this round's K fold policies (`strategy.cross_fit.folds`): fold k's trained on the episodes of
    rounds 0..r outside fold k (`gating.frames.fold_of`), with the round's settings, `cross_fit.steps_fraction` of
    its steps, and seed·1000 + 100 + k.

    Raises `ConfigError` when a fold holds no episode (fewer episodes than folds)."""
    folds = strategy.cross_fit.folds
    episodes = np.asarray(training_episodes(dataset_root, rounds))
    fold = fold_of(episodes, folds)
    if len(np.unique(fold)) < folds:
        raise ConfigError(f"strategy.cross_fit.folds={folds} is invalid for {len(episodes)} training episodes; "
                          f"expected at most as many folds as episodes")
    previous = _previous(previous_gate, settings, "folds")
    steps = strategy.cross_fit.fold_steps
    fold_settings = replace(settings, steps=steps(settings.steps),
                            round_steps=None if settings.round_steps is None else steps(settings.round_steps))
    return [_train_extra(train_dir / "folds" / f"fold_{k:02d}", previous[k] if len(previous) > k else None,
                         {int(e): 1.0 for e in episodes[fold != k]}, dataset_root=dataset_root, settings=fold_settings,
                         seed=seed * 1000 + 100 + k, shared=shared, policy=policy, rounds=rounds, repo_id=repo_id)
            for k in range(folds)]


def fit_round_gate(strategy: GatedConfig, *, dataset_root: Path, checkpoint: str, train_dir: Path, policy,
                   settings: TrainSettings, rounds: list[int], repo_id: str, seed: int,
                   previous_gate: str | None = None, shared_extras: Path | None = None) -> Path:
    """Fit and save the gate of the policy at `checkpoint` (trained on `rounds`); returns the gate folder.

    `shared_extras`: a folder of extra policies (ensemble members, fold policies) shared with other runs
    (`_train_extra`), e.g. the round-0 source's for a forked round 0."""
    t0 = time.perf_counter()
    doubt_settings = strategy.doubt_settings
    extra = dict(dataset_root=dataset_root, train_dir=Path(train_dir), previous_gate=previous_gate, seed=seed,
                 policy=policy, settings=settings, rounds=rounds, repo_id=repo_id, shared=shared_extras)
    members = []
    if doubt_settings is not None and doubt_settings.estimator == "ensemble":
        members = train_members(strategy, **extra)
    t_members = time.perf_counter() - t0
    folds = train_folds(strategy, **extra) if strategy.cross_fit.folds else []
    t_folds = time.perf_counter() - t0 - t_members
    runner = PolicyRunner(checkpoint)
    doubt = None
    if doubt_settings is not None:
        doubt = DoubtEstimator(doubt_settings, runner, [PolicyRunner(m) for m in members])
    frames = load_frame_set(dataset_root, training_episodes(dataset_root, rounds), runner, doubt,
                            [PolicyRunner(f) for f in folds])
    bundle = strategy.fit_gate(frames, seed=seed)
    bundle.members, bundle.folds = members, folds
    bundle.metrics |= {"members_seconds": round(t_members, 2), "folds_seconds": round(t_folds, 2),
                       "fit_seconds": round(time.perf_counter() - t0, 2), **discrepancy_quantiles(frames)}
    folder = bundle.save(Path(train_dir) / GATE_DIR)
    logger.info("gate of %s: thresholds %s, fit %s", strategy.type, bundle.thresholds, bundle.metrics)
    return folder


def discrepancy_quantiles(frames) -> dict[str, float]:
    """Median and 90th percentile of the labelled frames' discrepancy, in-sample and (cross-fitted) held-out."""
    out = {}
    sources = {"in_sample": frames.in_sample_discrepancy}
    if frames.heldout_proposal is not None:
        sources["heldout"] = frames.discrepancy
    for name, d in sources.items():
        d = d[frames.labeled]
        if len(d):
            out |= {f"discrepancy_{name}_median": float(np.median(d)),
                    f"discrepancy_{name}_p90": float(np.quantile(d, 0.9))}
    return out


def gate_metrics(dataset_root: Path, round_index: int, gate: str) -> dict:
    """A collected round's gate numbers (`gate_*` keys of the loop's metrics row).

    `gate` is the bundle the round was collected with. Returns its thresholds, the fraction of steps the gate gave
    the expert, the switches (to the expert, back, and per trigger where the strategy names them), and on the
    round's frames, against the states the learner got wrong (‖policy_action − expert_action‖ >
    `thresholds["discrepancy"]`): the AUROC of `gate_score` and the accuracy of the expert-in-control flag.
    """
    bundle = GateBundle.load(gate)
    table = read_episode_table(dataset_root)
    rows = table[table["dagger_round"] == round_index]
    stats: dict[str, float] = {}
    for extra in rows["extra"]:
        for key, value in json.loads(extra or "{}").get("gate_stats", {}).items():
            if key.startswith(("steps", "switches")):
                stats[key] = stats.get(key, 0) + value
    frames = read_frames(dataset_root, rows["episode_index"].tolist(),
                         [schema.POLICY_ACTION, schema.EXPERT_ACTION, schema.GATE_SCORE, schema.INTERVENTION])
    proposal, expert = (np.stack(frames[k].to_numpy()) for k in (schema.POLICY_ACTION, schema.EXPERT_ACTION))
    score = np.stack(frames[schema.GATE_SCORE].to_numpy()).reshape(-1)
    wrong = np.linalg.norm(proposal - expert, axis=1) > bundle.thresholds["discrepancy"]
    out = {f"gate_{k}": v for k, v in bundle.thresholds.items()}
    out |= {f"gate_{k}": v for k, v in stats.items()}
    out["gate_fraction_gated"] = stats.get("steps_gated", 0) / max(stats.get("steps", 0), 1)
    out["gate_auroc"] = auroc(score, wrong)
    out["gate_accuracy"] = accuracy(np.stack(frames[schema.INTERVENTION].to_numpy()).reshape(-1), wrong)
    out["gate_wrong_fraction"] = float(wrong.mean()) if len(wrong) else float("nan")
    return out
