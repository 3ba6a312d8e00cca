"""The `lerobot-dagger` commands: each a config, a call into the library, and a printed result.

    lerobot-dagger run --config_path=configs/demo.yaml                                    (loop.run)
    lerobot-dagger record-demos --scene.task=transfer_cube --episodes=20 --root=data/cube
    lerobot-dagger collect --root=data/cube --checkpoint=outputs/train/round_00 --strategy.type=hg_dagger
    lerobot-dagger train --dataset_root=data/cube --policy.type=act --output_dir=outputs/r1 --train.steps=3000
    lerobot-dagger eval --checkpoint=outputs/r1 --scene.task=transfer_cube --eval.episodes=50

The config-driven commands are draccus configs parsed by `lerobot.configs.parser.wrap()` (`--config_path=...yaml`
and `--policy.type=act --policy.dim_model=128` work as in `lerobot-train`); they compose the stage settings of
`config`. Checkpoint arguments take a `pretrained_model` folder, a checkpoint step folder or a training run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

from lerobot_dagger.checkpoints import check_policy_features, scene_for_policy
from lerobot_dagger.collection import collect_round, collection_seed, scene_for_dataset
from lerobot_dagger.config import (
    CollectionSettings,
    CostSettings,
    EvalSettings,
    SceneSettings,
    TeleopSettings,
    TrainSettings,
)
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.evaluate import evaluate
from lerobot_dagger.loop import RunConfig, read_progress, run
from lerobot_dagger.plots import RUN_FIGURE
from lerobot_dagger.provenance import INFO, INFO_BACKUP, read_episode_table
from lerobot_dagger.recovery import recover
from lerobot_dagger.rerun_logging import LiveView
from lerobot_dagger.strategies import BCConfig, HGDAggerConfig, StrategyConfig
from lerobot_dagger.training import train_policy


def _draccus_command(fn, config_cls) -> int:
    """Parse `sys.argv` into `config_cls` with LeRobot's `parser.wrap()` and call `fn(cfg)`. `--help` of a command
    with a strategy also lists every strategy's options (draccus shows only those of the `--strategy.type` given)."""
    import sys

    from lerobot.configs import parser

    def entry(cfg):
        return fn(cfg)

    # parser.wrap reads the config class off the first parameter's annotation, which must be the class itself
    # (annotations are strings under `from __future__ import annotations`).
    entry.__annotations__["cfg"] = config_cls
    wants_help = any(a in ("-h", "--help") for a in sys.argv[1:])
    try:
        parser.wrap()(entry)()
    except SystemExit:
        if wants_help and "strategy" in {f.name for f in dataclasses.fields(config_cls)}:
            print(strategy_options_help())
        raise
    return 0


def strategy_options_help() -> str:
    """Every registered strategy, what it is (its module's first docstring line) and its `--strategy.*` options."""
    import sys
    import textwrap
    import typing

    lines = ["", "Strategies (`--strategy.type=NAME`; `--strategy.type=NAME --help` describes its options):"]
    for name in sorted(StrategyConfig.get_known_choices()):
        cls = StrategyConfig.get_choice_class(name)
        own = cls.__dict__.get("__doc__") or ""
        if own.startswith(f"{cls.__name__}("):  # the signature dataclasses write where there is no docstring
            own = ""
        doc = (own or sys.modules[cls.__module__].__doc__ or "").strip().split("\n\n")[0]
        doc = " ".join(doc.split()).removeprefix(f"`{name}`: ")
        hints = typing.get_type_hints(cls)
        options = [f"--strategy.{f.name}" + (".*" if dataclasses.is_dataclass(hints[f.name]) else "")
                   for f in dataclasses.fields(cls)]
        lines.append("  " + textwrap.shorten(f"{name}: {doc}", width=116, placeholder=" …"))
        lines += textwrap.wrap(" ".join(options) or "(no options)", width=112, initial_indent="      ",
                               subsequent_indent="      ")
    return "\n".join(lines)


def _print_json(doc: dict) -> None:
    print(json.dumps(doc, indent=2, default=str))


# --------------------------------------------------------------------------------------------------------- run
def run_main() -> int:
    """`lerobot-dagger run`: the loop (`loop.run`); prints where its outputs are and the success per round."""

    def main(cfg: RunConfig) -> None:
        out = run(cfg)
        progress = read_progress(out)
        last = progress["checkpoints"][str(max(progress["completed_rounds"]))]
        print(f"dataset:     {out / 'dataset'}")
        print(f"metrics:     {out / 'metrics.jsonl'}")
        print(f"plot:        {out / RUN_FIGURE}")
        print(f"checkpoints: {out / 'train'} (last: {last})")
        for line in (out / "metrics.jsonl").read_text().splitlines():
            m = json.loads(line)
            print(
                f"  round {m['round']}: success {m['success_rate']:.2f} [{m['success_ci_low']:.2f}, "
                f"{m['success_ci_high']:.2f}] over {m['n_eval_episodes']} eps, {m['cumulative_expert_labels']} labels"
            )

    return _draccus_command(main, RunConfig)


# ------------------------------------------------------------------------------------- record-demos / collect
@dataclass
class RecordDemosConfig:
    """`lerobot-dagger record-demos`: expert demonstrations (round 0) into a new or existing LeRobot dataset."""

    # The dataset folder to create or append to.
    root: Path | None = None
    scene: SceneSettings = field(default_factory=SceneSettings)
    collection: CollectionSettings = field(default_factory=CollectionSettings)
    # Number of demonstrations.
    episodes: int = 10
    # Base seed of the episodes (`collection.collection_seed`).
    seed: int = 0
    # Round index of the demonstrations.
    round: int = 0
    # How demonstrations are executed, e.g. `--demos.execution_noise_std=0.02` (DART disturbances, clean labels).
    demos: BCConfig = field(default_factory=BCConfig)
    # The expert-cost model (`expert_cost` per episode).
    cost: CostSettings = field(default_factory=CostSettings)


@dataclass
class CollectConfig:
    """`lerobot-dagger collect`: one round of corrections with a policy and a strategy, appended as a new round."""

    # An existing LeRobot dataset to append to (record demos first).
    root: Path | None = None
    scene: SceneSettings = field(default_factory=SceneSettings)
    collection: CollectionSettings = field(default_factory=CollectionSettings)
    # The learner: a pretrained_model, checkpoint step or training run folder.
    checkpoint: str | None = None
    strategy: StrategyConfig = field(default_factory=HGDAggerConfig)
    # Number of rollouts.
    episodes: int = 10
    # Base seed of the episodes (`collection.collection_seed`).
    seed: int = 0
    # Round index of the new episodes; None = one more than the dataset's highest round.
    round: int | None = None
    # Gated strategies: the gate folder fit for this checkpoint (`train/round_XX/gate` of a run).
    gate: str | None = None
    # The expert-cost model (`expert_cost` per episode).
    cost: CostSettings = field(default_factory=CostSettings)


def _check_collection_args(root, episodes: int, seed: int) -> None:
    if root is None:
        raise ConfigError("--root is required: the dataset folder")
    if episodes < 1:
        raise ConfigError(f"episodes={episodes!r} is invalid; expected an integer >= 1")
    if seed < 0:
        raise ConfigError(f"seed={seed!r} is invalid; expected an integer >= 0")


def _validate_collection(scene: SceneSettings, collection: CollectionSettings, strategy, cost: CostSettings) -> None:
    """Every setting of a collecting command checked before the dataset (or its lock file) is touched."""
    for part in (scene, collection, strategy, cost):
        part.validate()


def _live_view(root: Path, collection: CollectionSettings):
    """A `LiveView` context when `collection.viz` is on (saved to `<root>.live.rrd` without a display)."""
    if not collection.viz:
        return contextlib.nullcontext()
    return LiveView(f"lerobot_dagger/{Path(root).name}", save_path=Path(f"{root}.live.rrd"), spawn=True)


def record_demos(cfg: RecordDemosConfig) -> dict:
    """Record `cfg.episodes` expert demonstrations as round `cfg.round`; returns the round's counts."""
    _check_collection_args(cfg.root, cfg.episodes, cfg.seed)
    if cfg.round < 0:
        raise ConfigError(f"round={cfg.round!r} is invalid; expected an integer >= 0")
    _validate_collection(cfg.scene, cfg.collection, cfg.demos, cfg.cost)
    scene = scene_for_dataset(cfg.root, cfg.scene)
    seeds = [collection_seed(cfg.seed, cfg.round, i) for i in range(cfg.episodes)]
    with DatasetLock(cfg.root), _live_view(cfg.root, cfg.collection) as live:
        return collect_round(
            Path(cfg.root), scene=scene, collection=cfg.collection, strategy=cfg.demos, round_index=cfg.round,
            seeds=seeds, checkpoint=None, repo_id=f"local/{Path(cfg.root).name}", live=live, cost=cfg.cost,
        )


def collect(cfg: CollectConfig) -> dict:
    """Collect one round with `cfg.strategy` and the policy at `cfg.checkpoint`; returns the round's counts."""
    _check_collection_args(cfg.root, cfg.episodes, cfg.seed)
    root = Path(cfg.root)
    if not (root / INFO).exists() and not (root / INFO_BACKUP).exists():
        raise ConfigError(f"--root must be an existing LeRobot dataset (meta/info.json; `lerobot-dagger record-demos` "
                          f"creates one), got {cfg.root}")
    if cfg.strategy.needs_policy and cfg.checkpoint is None:
        raise ConfigError(f"strategy {cfg.strategy.type!r} needs --checkpoint=<pretrained_model or run folder>")
    if cfg.strategy.needs_signals and cfg.gate is None:
        raise ConfigError(f"strategy {cfg.strategy.type!r} needs --gate=<the gate folder fit for the checkpoint, "
                          f"e.g. RUN/train/round_XX/gate>")
    _validate_collection(cfg.scene, cfg.collection, cfg.strategy, cfg.cost)
    scene = scene_for_dataset(root, cfg.scene)
    with DatasetLock(root), _live_view(cfg.root, cfg.collection) as live:
        recover(root)  # an interrupted write is rolled back before the table below is read
        table = read_episode_table(root)
        round_index = cfg.round if cfg.round is not None else int(table["dagger_round"].max()) + 1 if len(table) else 0
        seeds = [collection_seed(cfg.seed, round_index, i) for i in range(cfg.episodes)]
        counts = collect_round(
            Path(cfg.root),
            scene=scene,
            collection=cfg.collection,
            strategy=cfg.strategy,
            round_index=round_index,
            seeds=seeds,
            checkpoint=cfg.checkpoint,
            live=live,
            gate=cfg.gate,
            cost=cfg.cost,
        )
    return counts | {"round": round_index}


def record_demos_main() -> int:
    """`lerobot-dagger record-demos`."""
    return _draccus_command(lambda cfg: _print_json(record_demos(cfg)), RecordDemosConfig)


def collect_main() -> int:
    """`lerobot-dagger collect`."""
    return _draccus_command(lambda cfg: _print_json(collect(cfg)), CollectConfig)


# ------------------------------------------------------------------------------------------------------ teleop
@dataclass
class TeleopConfig:
    """`lerobot-dagger teleop`: a person corrects the policy at `checkpoint`; episodes appended as a new round."""

    # The dataset folder to create or append to.
    root: Path | None = None
    # The policy the person watches: a pretrained_model, checkpoint step or training run folder.
    checkpoint: str | None = None
    scene: SceneSettings = field(default_factory=SceneSettings)
    collection: CollectionSettings = field(default_factory=CollectionSettings)
    teleop: TeleopSettings = field(default_factory=TeleopSettings)
    # Episodes to record (a re-recorded one repeats its seed and counts once).
    episodes: int = 5
    # Base seed of the episodes (`collection.collection_seed`).
    seed: int = 0
    # Round index of the new episodes; None = one more than the dataset's highest round.
    round: int | None = None
    # The expert-cost model (`expert_cost` per episode: the person's labelled frames).
    cost: CostSettings = field(default_factory=CostSettings)


def teleop(cfg: TeleopConfig) -> dict:
    """Run a teleop session as `cfg` says; returns what it saved. Everything is checked before the dataset is
    touched: the settings, the checkpoint against the scene, and the device (its package and the hardware)."""
    from lerobot_dagger.collection import open_recorder
    from lerobot_dagger.teleop.devices import make_device
    from lerobot_dagger.teleop.session import run_teleop

    _check_collection_args(cfg.root, cfg.episodes, cfg.seed)
    if cfg.checkpoint is None:
        raise ConfigError("--checkpoint=<pretrained_model or run folder> is required: the policy to correct")
    _validate_collection(cfg.scene, cfg.collection, cfg.teleop, cfg.cost)
    root = Path(cfg.root)
    scene = scene_for_dataset(root, scene_for_policy(cfg.checkpoint, cfg.scene))  # an existing dataset decides
    check_policy_features(cfg.checkpoint, scene.features(cfg.collection.use_videos),
                          where=f"task={scene.task}, obs_type={scene.obs_type}")
    device = make_device(cfg.teleop)
    try:
        with DatasetLock(root), _live_view(cfg.root, cfg.collection) as live:
            recorder, table = open_recorder(root, scene, cfg.collection, f"local/{root.name}")
            if cfg.round is not None:
                round_index = cfg.round
            else:
                round_index = int(table["dagger_round"].max()) + 1 if table is not None and len(table) else 1
            seeds = [collection_seed(cfg.seed, round_index, i) for i in range(cfg.episodes)]
            with recorder:
                report = run_teleop(recorder, checkpoint=cfg.checkpoint, scene=scene, collection=cfg.collection,
                                    teleop=cfg.teleop, seeds=seeds, round_index=round_index, device=device,
                                    cost=cfg.cost, live=live)
    finally:
        device.close()
    return {"round": round_index, "saved_episodes": report.saved, "marks": report.marks,
            "discarded": report.discarded, "rerecorded": report.rerecorded, "stopped": report.stopped}


def teleop_main() -> int:
    """`lerobot-dagger teleop`."""
    return _draccus_command(lambda cfg: _print_json(teleop(cfg)), TeleopConfig)


# -------------------------------------------------------------------------------------------------------- eval
@dataclass
class EvalConfig:
    """`lerobot-dagger eval`: success rate of a checkpoint with a Wilson 95% interval on held-out seeds. The scene
    observes what the policy reads (object poses, or its cameras at its image size), whatever `--scene.obs_type`."""

    # The policy: a pretrained_model, checkpoint step or training run folder.
    checkpoint: str | None = None
    scene: SceneSettings = field(default_factory=SceneSettings)
    eval: EvalSettings = field(default_factory=lambda: EvalSettings(episodes=50))
    # Base of the held-out seeds (`evaluate.eval_seeds`).
    seed: int = 0
    # Also write the result as JSON here.
    output: Path | None = None


def evaluate_checkpoint(cfg: EvalConfig) -> dict:
    """Evaluate `cfg.checkpoint`; returns (and optionally writes) the result as a dict."""
    if cfg.checkpoint is None:
        raise ConfigError("--checkpoint=<pretrained_model or run folder> is required")
    cfg.scene.validate()
    scene = scene_for_policy(cfg.checkpoint, cfg.scene)  # a camera policy is shown its cameras
    result = evaluate(cfg.checkpoint, scene, cfg.eval, seed=cfg.seed)
    out = {"checkpoint": str(cfg.checkpoint), "task": scene.task, **result.as_dict()}
    if cfg.output is not None:
        Path(cfg.output).write_text(json.dumps(out, indent=2))
    return out


def eval_main() -> int:
    """`lerobot-dagger eval`."""
    return _draccus_command(lambda cfg: _print_json(evaluate_checkpoint(cfg)), EvalConfig)


# ------------------------------------------------------------------------------------------------------- train
@dataclass
class TrainConfig:
    """`lerobot-dagger train`: retrain a stock policy on chosen rounds of a DAgger dataset (LeRobot's trainer).

    Example:
        lerobot-dagger train --dataset_root=data/cube_dagger --policy.type=act --policy.dim_model=128 \\
          --policy.n_encoder_layers=2 --policy.chunk_size=20 --policy.n_action_steps=20 --policy.device=cpu \\
          --rounds='[0,1,2]' --train.view.mode=weighted --train.view.recency_decay=0.8 \\
          --init_from=outputs/round1 --output_dir=outputs/round2 --train.steps=3000 --train.batch_size=64
    """

    # Folder of the LeRobotDataset v3 (meta/, data/).
    dataset_root: Path | None = None
    # The policy to train (`--policy.type=act|diffusion` + any of its fields).
    policy: PreTrainedConfig | None = None
    # New run folder (must not exist).
    output_dir: Path | None = None
    # The dataset's repo id (a label for LeRobot; nothing is downloaded).
    repo_id: str = "local/dagger"
    # Rounds to train on (`--rounds='[0,1]'`); unset = all.
    rounds: list[int] | None = None
    # Warm start checkpoint (pretrained_model / checkpoint step / run folder); unset = from scratch.
    init_from: Path | None = None
    # Seeds LeRobot's set_seed and the sampler order.
    seed: int = 0
    train: TrainSettings = field(default_factory=TrainSettings)


def train(cfg: TrainConfig) -> dict:
    """Train as `cfg` says; returns the `TrainResult` as a dict (without the per-step losses)."""
    missing = [name for name in ("dataset_root", "policy", "output_dir") if getattr(cfg, name) is None]
    if missing:
        raise ConfigError(f"lerobot-dagger train needs {', '.join('--' + m for m in missing)} (e.g. --policy.type=act)")
    result = train_policy(cfg.dataset_root, policy=cfg.policy, output_dir=cfg.output_dir, settings=cfg.train,
                          repo_id=cfg.repo_id, rounds=cfg.rounds, init_from=cfg.init_from, seed=cfg.seed)
    return {k: v for k, v in dataclasses.asdict(result).items() if k != "losses"}


def train_main() -> int:
    """`lerobot-dagger train`."""
    logging.basicConfig(level=logging.INFO)
    return _draccus_command(lambda cfg: print(json.dumps(train(cfg), default=str)), TrainConfig)
