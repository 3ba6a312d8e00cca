"""The DAgger loop: rounds of collect → aggregate → retrain (LeRobot's trainer) → evaluate, with resume.

Round 0 records `initial_demos` expert demonstrations (or takes the episodes of `initial_dataset`, any LeRobot
dataset, or is copied from another run's round 0 with `round0_from`: `fork_round0`); rounds 1..K roll out the
current policy under the strategy (`bc` records more demonstrations instead: the baseline at an equal label
budget). All rounds go into one LeRobotDataset (`output_dir/dataset`, round index per episode); each round trains
on rounds 0..r, fine-tuned from round r-1's checkpoint or from scratch, or trains a residual head on a frozen
round-0 base (`--train.mode`, `round_training`), and is evaluated on held-out seeds (the same seeds every round).

The config composes the stage settings of `config`: `scene`, `collection`, `train`, `eval`.

Layout of `output_dir`::

    config.json            the resolved config (`--config_path` accepts it)
    dataset/               LeRobotDataset v3 (+ meta/dagger_episodes.parquet, the per-episode table)
    train/round_XX/        LeRobot training run of round XX (checkpoints/last/pretrained_model); gated strategies
                           add gate/ (the gate fit on rounds 0..XX, used to collect round XX+1), with an
                           ensemble doubt members/member_KK/ (the ensemble's other policies), with cross-fitting
                           folds/fold_KK/ (the fold policies)
    metrics.jsonl          one JSON object per completed round
    success_vs_labels.png  success (Wilson 95%) vs cumulative expert labels, redrawn after every round
    progress.json          completed rounds, their checkpoints and gates (what `--resume=true` continues from)

Seeds: collection episodes follow `collection.collection_seed(seed, r, i)`, evaluation `evaluate.eval_seeds(seed, n)`,
disjoint from every collection seed.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import lerobot.policies  # noqa: F401  (registers the `act`, `diffusion`, ... policy config types for draccus)
from lerobot.configs.policies import PreTrainedConfig

import lerobot_dagger.policies  # noqa: F401  (registers `act_residual` / `diffusion_residual`)
from lerobot_dagger.adoption import adopt
from lerobot_dagger.collection import MAX_EPISODES_PER_ROUND, collect_round, collection_seed, scene_for_dataset
from lerobot_dagger.config import (
    CollectionSettings,
    CostSettings,
    EvalSettings,
    SceneSettings,
    TrainSettings,
    default_policy,
)
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.dataset_tools import copy_dataset
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.evaluate import evaluate
from lerobot_dagger.gate_training import SHARED_EXTRAS, fit_round_gate, gate_metrics
from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.plots import RUN_FIGURE, plot_runs
from lerobot_dagger.provenance import INFO, atomic_write_bytes, read_episode_table, write_info_backup
from lerobot_dagger.recovery import recover
from lerobot_dagger.rerun_logging import LiveView
from lerobot_dagger.schema import ACTION_DIM
from lerobot_dagger.strategies import BCConfig, DAggerConfig, GatedConfig, StrategyConfig
from lerobot_dagger.training import train_policy

logger = logging.getLogger(__name__)


@dataclass
class RunConfig:
    """`lerobot-dagger run`: the whole loop. Every field can be set in YAML (`--config_path`) or on the CLI."""

    # The run folder (see the module docstring for its layout).
    output_dir: Path | None = None
    scene: SceneSettings = field(default_factory=SceneSettings)
    policy: PreTrainedConfig | None = field(default_factory=default_policy)
    # How rounds 1..K collect (`--strategy.type=hg_dagger ...`).
    strategy: StrategyConfig = field(default_factory=DAggerConfig)
    # Expert demonstrations of round 0.
    initial_demos: int = 10
    # Round 0 from an existing LeRobot dataset instead of `initial_demos` new demonstrations (one recorded by stock
    # LeRobot tools or by the plugin): copied into `output_dir/dataset` (the source is not changed), its episodes
    # backfilled as imported (`adoption`), the scene's observations taken from its features.
    initial_dataset: Path | None = None
    # How the round-0 demonstrations are executed (shared by every strategy), e.g.
    # `--demos.execution_noise_std=0.02` for DART disturbances with clean labels; plain demonstrations by default.
    demos: BCConfig = field(default_factory=BCConfig)
    # Round 0 copied from the completed round 0 of the run in this folder (its demonstrations, round-0 policy,
    # metrics row and cached re-evaluations) instead of repeating it; the two configs must agree on everything
    # round 0 depends on (`ROUND0_MAY_DIFFER`), e.g. strategies compared from one round 0 (`fork_round0`).
    # Read for a new run only; a resumed run keeps the value it was made with.
    round0_from: Path | None = None
    # Correction rounds after round 0 (0 = behaviour cloning on the demonstrations only).
    rounds: int = 2
    # Episodes collected in each round >= 1 (rollouts, or demonstrations for `bc`).
    episodes_per_round: int = 5
    collection: CollectionSettings = field(default_factory=CollectionSettings)
    # The expert-cost model (`expert_cost` per episode and `cumulative_expert_cost` per round).
    cost: CostSettings = field(default_factory=CostSettings)
    train: TrainSettings = field(default_factory=TrainSettings)
    eval: EvalSettings = field(default_factory=EvalSettings)
    # Base of every seed: collection episodes, training and held-out evaluation seeds.
    seed: int = 0
    # Continue a killed run in `output_dir` from its last completed round (the config must match its config.json
    # apart from `RESUME_MAY_CHANGE`).
    resume: bool = False
    # With resume: accept any change of the config against the run's config.json (e.g. another strategy for the
    # rounds still to come); the differences are logged.
    resume_force: bool = False

    def validate(self) -> None:
        if self.output_dir is None:
            raise ConfigError("output_dir is required (--output_dir=PATH)")
        if self.policy is None:
            raise ConfigError("a policy is required (--policy.type=act or diffusion)")
        for name in ("initial_demos", "episodes_per_round"):
            value = getattr(self, name)
            if not 1 <= value <= MAX_EPISODES_PER_ROUND:
                raise ConfigError(f"{name}={value!r} is invalid; expected an integer in [1, {MAX_EPISODES_PER_ROUND}]")
        if self.initial_dataset is not None and not (Path(self.initial_dataset) / INFO).is_file():
            raise ConfigError(f"initial_dataset={str(self.initial_dataset)!r} is invalid; expected a LeRobot dataset "
                              "folder (holding meta/info.json)")
        if self.rounds < 0:
            raise ConfigError(f"rounds={self.rounds!r} is invalid; expected an integer >= 0")
        if self.seed < 0:
            raise ConfigError(f"seed={self.seed!r} is invalid; expected an integer >= 0")
        for part in (self.scene, self.collection, self.cost, self.train, self.eval, self.demos, self.strategy):
            part.validate()
        folds = self.strategy.cross_fit.folds if isinstance(self.strategy, GatedConfig) else 0
        if self.initial_dataset is None and folds > self.initial_demos:
            raise ConfigError(f"strategy.cross_fit.folds={folds!r} is invalid with initial_demos="
                              f"{self.initial_demos}; expected at most as many folds as round 0's episodes")
        if self.train.mode == "residual":
            expected = f"{self.policy.type}_residual"
            if self.train.residual.type != expected:
                raise ConfigError(f"train.residual.type={self.train.residual.type!r} is invalid for policy.type="
                                  f"{self.policy.type!r}; expected {expected!r} (--train.mode=residual)")
            dims = getattr(self.train.residual, "corrected_dims", None) or []
            if any(d >= ACTION_DIM for d in dims):  # the head refuses it too, but only when round 1 trains
                raise ConfigError(f"train.residual.corrected_dims={dims} is invalid; expected indices of the scenes' "
                                  f"{ACTION_DIM} action dimensions, in [0, {ACTION_DIM})")
            if self.strategy.doubt_settings is not None:
                raise ConfigError(f"strategy.type={self.strategy.type!r} estimates doubt from the policy's dropout or "
                                  f"ensemble, which a residual head on a frozen base does not have; "
                                  f"--train.mode=residual takes strategies without doubt (e.g. hg_dagger)")


#: Fields a resumed run may change without `--resume_force=true`: how long it runs, how it is evaluated and how
#: many processes it uses; nothing that changes what the completed rounds mean.
RESUME_MAY_CHANGE = ("resume", "resume_force", "rounds", "eval.episodes", "eval.num_envs", "eval.device",
                     "collection.num_envs", "collection.viz", "train.num_workers", "policy.device")


#: Fields round 0 does not read (its demonstrations are executed by `demos` whatever the strategy, its policy is
#: trained for `train.steps` whatever the mode): runs that differ only in these share their round 0.
ROUND0_MAY_DIFFER = (*RESUME_MAY_CHANGE, "output_dir", "round0_from", "strategy", "rounds", "episodes_per_round",
                     "train.round_steps", "train.mode", "train.residual")


def config_changes(old: dict, new: dict, may_change: tuple[str, ...] = RESUME_MAY_CHANGE) -> list[str]:
    """"field: old → new" for each leaf of two encoded configs that differs, outside `may_change` (dotted field
    names; a name covers its sub-fields)."""
    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict) and v:
                out |= flat(v, key + ".")
            else:
                out[key] = v
        return out

    a, b = flat(old), flat(new)
    return [f"{k}: {a.get(k, '<unset>')!r} → {b.get(k, '<unset>')!r}" for k in sorted(a.keys() | b.keys())
            if a.get(k) != b.get(k) and not any(k == f or k.startswith(f + ".") for f in may_change)]


def encode_config(cfg: RunConfig) -> dict:
    """`cfg` as the JSON document `save_config` writes."""
    with draccus.config_type("json"):
        return json.loads(json.dumps(draccus.encode(cfg), default=str))


def read_today(encoded: dict) -> dict:
    """An encoded run config written by some version (a run's `config.json`, a study record's) as this version reads
    it, encoded: fields added since take their defaults (which keep the old behaviour), so they are no change; one
    this version cannot decode (a field since removed) is returned as written, to be compared so."""
    try:
        return encode_config(draccus.decode(RunConfig, encoded))
    except draccus.utils.DraccusException:
        return encoded


def saved_config(path: Path) -> dict:
    """A run's `config.json` as this version reads it (`read_today`)."""
    return read_today(json.loads(path.read_text()))


def save_config(cfg: RunConfig, path: Path) -> None:
    """Write `cfg` as JSON (enum fields of LeRobot's policy configs do not round-trip through YAML)."""
    with draccus.config_type("json"), open(path, "w") as f:
        draccus.dump(cfg, f, indent=2)


def load_config(path: Path, args: list[str] | None = None) -> RunConfig:
    """A `RunConfig` from a YAML preset or a run's `config.json`, with draccus `--field=value` overrides."""
    with draccus.config_type("json" if Path(path).suffix == ".json" else "yaml"):
        return draccus.parse(RunConfig, config_path=path, args=args or [])


def read_progress(out: Path) -> dict:
    """`progress.json` of a run: completed rounds and their checkpoints (empty for a new run)."""
    path = out / "progress.json"
    return json.loads(path.read_text()) if path.exists() else {"completed_rounds": [], "checkpoints": {}}


def _write_progress(out: Path, progress: dict) -> None:
    atomic_write_bytes(out / "progress.json", json.dumps(progress, indent=2).encode())


def _completed_metrics(metrics_path: Path, progress: dict) -> tuple[int, float]:
    """Keep the metrics rows of completed rounds only (a row is written after its round completes); returns the
    cumulative expert labels and cost so far."""
    if not metrics_path.exists():
        return 0, 0.0
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["round"] in progress["completed_rounds"]]
    metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    last = max(rows, key=lambda r: r["round"], default={})
    return last.get("cumulative_expert_labels", 0), last.get("cumulative_expert_cost", 0.0)


def round_training(cfg: RunConfig, r: int, checkpoint: str | None, base: str | None) -> dict:
    """`train_policy`'s policy, settings, rounds and warm start for round `r` under `cfg.train.mode`.

    finetune: rounds 0..r from round r-1's weights (`round_steps`); retrain: rounds 0..r from scratch; residual:
    round 0 trains the base, later rounds a fresh residual head on the frozen base (round 0's checkpoint) over the
    correction rounds 1..r, every frame counted (zero-residual labels where nothing was corrected) with the view's
    onset windows oversampled, for `round_steps` steps under the head's own optimizer and LR presets.
    """
    train = cfg.train
    if r == 0 or train.mode == "retrain":
        return dict(policy=cfg.policy, settings=train, rounds=list(range(r + 1)), init_from=None)
    if train.mode == "finetune":
        return dict(policy=cfg.policy, settings=train, rounds=list(range(r + 1)), init_from=checkpoint)
    residual = dataclasses.replace(train.residual, base_path=str(base), base_files={}, device=cfg.policy.device)
    settings = dataclasses.replace(train.with_view(mode="all_weighted", recency_decay=None),
                                   steps=train.steps_for(True), scheduler=None, relative_actions=False)
    return dict(policy=residual, settings=settings, rounds=list(range(1, r + 1)), init_from=None)


def _run_round(cfg: RunConfig, out: Path, r: int, checkpoint: str | None, gate: str | None, live,
               base: str | None = None):
    """Collect, train and evaluate round `r` (and fit a gated strategy's next gate); returns (the round's metrics
    without labels so far, checkpoint, gate folder or None). `base`: round 0's checkpoint (residual rounds)."""
    strategy = cfg.demos if r == 0 else cfg.strategy
    n = (0 if cfg.initial_dataset is not None else cfg.initial_demos) if r == 0 else cfg.episodes_per_round
    gated = isinstance(cfg.strategy, GatedConfig)
    t_collect = time.perf_counter()
    counts = collect_round(
        out / "dataset", scene=cfg.scene, collection=cfg.collection, strategy=strategy, round_index=r,
        seeds=[collection_seed(cfg.seed, r, i) for i in range(n)],
        checkpoint=checkpoint if strategy.needs_policy else None, repo_id=f"local/{out.name}", live=live,
        gate=gate if r > 0 and gated else None, cost=cfg.cost,
    )
    collect_seconds = time.perf_counter() - t_collect
    train_dir = out / "train" / f"round_{r:02d}"
    if train_dir.exists():  # a kill during training: retrain the round from its start (deterministic)
        shutil.rmtree(train_dir)
    t0 = time.perf_counter()
    result = train_policy(
        out / "dataset", repo_id=f"local/{out.name}", output_dir=train_dir, seed=cfg.seed,
        **round_training(cfg, r, checkpoint, base),
    )
    train_seconds = time.perf_counter() - t0
    checkpoint = str(result.checkpoint_dir)
    gate_row = gate_metrics(out / "dataset", r, gate) if r > 0 and gated else {}
    new_gate = None
    if gated:
        t1 = time.perf_counter()
        new_gate = _fit_gate(cfg, out, r, checkpoint, gate)
        fitted = GateBundle.load(new_gate)
        gate_row |= {"gate_fit_seconds": round(time.perf_counter() - t1, 2), "gate_next": fitted.thresholds,
                     "gate_fit": fitted.metrics}
    ev = evaluate(checkpoint, cfg.scene, cfg.eval, seed=cfg.seed)
    row = {
        "run": out.name, "strategy": cfg.strategy.type, "round": r, "round_strategy": strategy.type, **ev.as_dict(),
        **counts, "collect_seconds": round(collect_seconds, 2), "train_steps": result.steps,
        "train_seconds": round(train_seconds, 2),
        "train_loss": result.final_loss, "checkpoint": checkpoint, **gate_row,
    }
    return row, checkpoint, new_gate


def _fit_gate(cfg: RunConfig, out: Path, r: int, checkpoint: str, previous_gate: str | None) -> str:
    """Fit the gated strategy's gate of round `r`'s checkpoint (saved in the round's training folder); a run forked
    from another's round 0 shares that round's extra policies with the other forks (`gate_training._train_extra`)."""
    shared = None
    source = None if cfg.round0_from is None else Path(cfg.round0_from) / "train" / "round_00"
    if r == 0 and source is not None and os.access(source, os.W_OK):  # a read-only source: train them here
        shared = source / SHARED_EXTRAS
    return str(fit_round_gate(
        cfg.strategy, dataset_root=out / "dataset", checkpoint=checkpoint, train_dir=out / "train" / f"round_{r:02d}",
        policy=cfg.policy, settings=cfg.train, rounds=list(range(r + 1)), repo_id=f"local/{out.name}", seed=cfg.seed,
        previous_gate=previous_gate, shared_extras=shared,
    ))


def run(cfg: RunConfig) -> Path:
    """Run (or resume) the loop; returns `output_dir`. See the module docstring for the layout."""
    cfg.validate()
    if cfg.initial_dataset is not None:
        cfg.scene = scene_for_dataset(cfg.initial_dataset, cfg.scene)
    out = Path(cfg.output_dir)
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise FileExistsError(f"{out} exists; pass --resume=true to continue it or choose another --output_dir")
    if cfg.resume and (out / "config.json").exists():
        saved = saved_config(out / "config.json")
        if 0 in read_progress(out)["completed_rounds"]:
            # Once a run has its round 0, where that came from is the run's own: a resume need not repeat it.
            cfg.round0_from = Path(saved["round0_from"]) if saved.get("round0_from") else None
        changes = config_changes(saved, encode_config(cfg))
        if changes and not cfg.resume_force:
            raise ConfigError(f"--resume=true with a config that differs from {out / 'config.json'}: "
                              + "; ".join(changes) + ". Resume with the run's own config (`--config_path="
                              f"{out / 'config.json'} --resume=true`), or pass --resume_force=true to continue "
                              "with these changes")
        if changes:
            logger.warning("resuming %s with a changed config (--resume_force): %s", out, "; ".join(changes))
    if cfg.round0_from is not None and not (out / "progress.json").exists():
        fork_round0(Path(cfg.round0_from), cfg)
    out.mkdir(parents=True, exist_ok=True)
    with DatasetLock(out / "dataset", command=f"lerobot-dagger run --output_dir={out}"):
        if (out / "dataset").exists():
            recover(out / "dataset")  # a kill inside a round's collection: back to its last committed episode
        elif cfg.initial_dataset is not None:
            _import_initial_dataset(Path(cfg.initial_dataset), out / "dataset")
        save_config(cfg, out / "config.json")
        return _run_rounds(cfg, out)


def fork_round0(src: Path, cfg: RunConfig) -> Path:
    """Make `cfg.output_dir` a run whose round 0 is that of the run in `src`, copied: the dataset (round 0's
    episodes only), `train/round_00` (its policy; not a gate, which a gated strategy fits on its first resume),
    the round-0 metrics row (renamed to this run and strategy) and the cached re-evaluations of its checkpoint.
    `run(cfg)` then continues from round 1 as from a resumed run, bit for bit as if it had run round 0 itself
    (round 0 is a function of the config fields outside `ROUND0_MAY_DIFFER`).

    The copy is staged beside the run folder and appears complete or not at all. Raises, before writing anything:
    `FileExistsError` if `cfg.output_dir` holds files; `ConfigError` if `src` has not completed round 0, its
    dataset holds episodes of later rounds (fork a run made with `rounds=0`), or its config differs from `cfg` in
    a field round 0 depends on (each difference named).
    """
    src, out = Path(src), Path(cfg.output_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists; round0_from={str(src)!r} starts a new run only")
    progress = read_progress(src)
    if 0 not in progress["completed_rounds"]:
        why = "no progress.json there" if not (src / "progress.json").exists() else "its round 0 is not complete"
        raise ConfigError(f"round0_from={str(src)!r} is invalid; expected a run folder with a completed round 0 "
                          f"({why})")
    later = sorted({int(r) for r in read_episode_table(src / "dataset")["dagger_round"]} - {0})
    if later:
        raise ConfigError(f"round0_from={str(src)!r} is invalid: its dataset holds episodes of rounds {later}; "
                          "expected a run with round 0 only (make it with --rounds=0)")
    changes = config_changes(saved_config(src / "config.json"), encode_config(cfg), may_change=ROUND0_MAY_DIFFER)
    if changes:
        raise ConfigError(f"round0_from={str(src)!r} is invalid: its round 0 was made with another config: "
                          + "; ".join(changes))
    old = progress["checkpoints"]["0"]
    new = str(out / Path(old).resolve().relative_to(src.resolve()))
    staging = out.with_name(f".{out.name}.fork")
    if staging.exists():  # a kill during an earlier fork
        shutil.rmtree(staging)
    (staging / "train").mkdir(parents=True)
    # A reader takes no lock (several runs fork one round 0 at once); the run's `recover` drops anything uncommitted.
    copy_dataset(src / "dataset", staging / "dataset")
    write_info_backup(staging / "dataset", f"local/{out.name}")  # the repo id the run's own rounds use
    shutil.copytree(src / "train" / "round_00", staging / "train" / "round_00",
                    ignore=shutil.ignore_patterns("gate", "members", "folds", SHARED_EXTRAS))
    row = next(r for r in map(json.loads, (src / "metrics.jsonl").read_text().splitlines()) if r["round"] == 0)
    row = {k: v for k, v in row.items() if not k.startswith("gate_")}
    row |= {"run": out.name, "strategy": cfg.strategy.type, "checkpoint": new}
    (staging / "metrics.jsonl").write_text(json.dumps(row) + "\n")
    for cache in src.glob("reeval_*.jsonl"):
        lines = [r | {"checkpoint": new} for r in map(json.loads, cache.read_text().splitlines())
                 if r["checkpoint"] == old]
        (staging / cache.name).write_text("".join(json.dumps(r) + "\n" for r in lines))
    _write_progress(staging, {"completed_rounds": [0], "checkpoints": {"0": new}, "gates": {}})
    save_config(cfg, staging / "config.json")
    if out.exists():
        out.rmdir()
    staging.rename(out)
    logger.info("round 0 of %s copied from %s", out, src)
    return out


def _import_initial_dataset(src: Path, dataset: Path) -> None:
    """Copy `src` to `dataset` and backfill its DAgger columns there; the copy appears only when complete."""
    staging = dataset.with_name(f".{dataset.name}.import")
    if staging.exists():  # a kill during an earlier import
        shutil.rmtree(staging)
    copy_dataset(src, staging)
    report = adopt(staging)
    if report is not None:
        logger.info("round 0 from %s: %s", src, report.summary())
    staging.rename(dataset)


def _run_rounds(cfg: RunConfig, out: Path) -> Path:
    progress = read_progress(out)
    metrics_path = out / "metrics.jsonl"
    cumulative_labels, cumulative_cost = _completed_metrics(metrics_path, progress)
    live = None
    if cfg.collection.viz:
        live = LiveView(f"lerobot_dagger/{cfg.scene.task}", save_path=out / "live.rrd", spawn=True)
    checkpoint = gate = None
    gates = progress.setdefault("gates", {})
    for r in range(cfg.rounds + 1):
        if r in progress["completed_rounds"]:
            checkpoint, gate = progress["checkpoints"][str(r)], gates.get(str(r))
            if gate is None and isinstance(cfg.strategy, GatedConfig) and r + 1 not in progress["completed_rounds"]:
                # resumed under a gated strategy after rounds completed without one (e.g. a shared round 0)
                gate = gates[str(r)] = _fit_gate(cfg, out, r, checkpoint, None)
                _write_progress(out, progress)
            continue
        row, checkpoint, gate = _run_round(cfg, out, r, checkpoint, gate, live, progress["checkpoints"].get("0"))
        cumulative_labels += row["expert_labels"]
        cumulative_cost += row["expert_cost"]
        row = {**row, "cumulative_expert_labels": cumulative_labels, "cumulative_expert_cost": cumulative_cost}
        with metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        progress["completed_rounds"].append(r)
        progress["checkpoints"][str(r)] = checkpoint
        if gate is not None:
            gates[str(r)] = gate
        _write_progress(out, progress)
        plot_runs([metrics_path], out / RUN_FIGURE)
        logger.info("round %d: success %.2f [%.2f, %.2f], %d cumulative labels", r, row["success_rate"],
                    row["success_ci_low"], row["success_ci_high"], cumulative_labels)
    if live is not None:
        live.close()
    return out
