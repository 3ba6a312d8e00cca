"""The loop's steps as commands of their own, for users who bring their own dataset or policy.

    lerobot-dagger record-demos --task=transfer_cube --episodes=20 --root=data/cube
    lerobot-dagger collect --root=data/cube --checkpoint=.../pretrained_model --strategy.type=hg_dagger --episodes=10
    lerobot-dagger train --dataset_root=data/cube --policy.type=act ...        (lerobot_dagger.training)
    lerobot-dagger eval --checkpoint=.../pretrained_model --task=transfer_cube --episodes=50

Each is a draccus config parsed by `lerobot.configs.parser.wrap()` and a call into the library.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_dagger.collect import ExpertSpec, SceneConfig
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.strategies import BCConfig, HGDAggerConfig, StrategyConfig

#: Seeds of `record-demos` / `collect` episodes start here unless `--seed` says otherwise; `eval` uses a
#: disjoint range (`loop.EVAL_SEED_OFFSET`).
DEFAULT_COLLECT_SEED = 0


@dataclass
class RecordingConfig(SceneConfig):
    """What `record-demos` and `collect` share: where to record, how many episodes, the operator."""

    root: Path | None = None
    episodes: int = 10
    seed: int = DEFAULT_COLLECT_SEED
    use_videos: bool = True
    num_envs: int = 1
    expert: ExpertSpec = field(default_factory=ExpertSpec)
    # Live rerun view of the frames as they are recorded (saved to <root>.live.rrd when there is no display).
    viz: bool = False

    def live_view(self):
        """A `LiveView` context when `viz` is on, else a no-op context yielding None."""
        if not self.viz:
            return contextlib.nullcontext()
        from lerobot_dagger.rerun_view import LiveView

        return LiveView(f"lerobot_dagger/{Path(self.root).name}", save_path=Path(f"{self.root}.live.rrd"), spawn=True)


@dataclass
class RecordDemosConfig(RecordingConfig):
    """Record expert demonstrations (round 0) into a new or existing LeRobot dataset."""

    round: int = 0
    # How demonstrations are executed, e.g. `--demos.execution_noise_std=0.02` (DART disturbances, clean labels).
    demos: BCConfig = field(default_factory=BCConfig)


@dataclass
class CollectConfig(RecordingConfig):
    """One round of corrections with a given policy checkpoint and strategy, appended as a new round."""

    checkpoint: str | None = None
    strategy: StrategyConfig = field(default_factory=HGDAggerConfig)
    # Round index of the new episodes; None = one more than the dataset's highest round.
    round: int | None = None


@dataclass
class EvalConfig(SceneConfig):
    """Success rate of a checkpoint with a Wilson 95% interval on held-out seeds."""

    checkpoint: str | None = None
    episodes: int = 50
    seed: int = 0
    num_envs: int = 1
    device: str = "cpu"
    # Write the result as JSON here (printed either way).
    output: Path | None = None


def record_demos(cfg: RecordDemosConfig) -> dict:
    from lerobot_dagger.loop import collect_round, collection_seed

    cfg.validate_scene()
    if cfg.root is None:
        raise ConfigError("--root is required: the dataset folder to create or append to")
    seeds = [collection_seed(cfg.seed, cfg.round, i) for i in range(cfg.episodes)]
    with cfg.live_view() as live:
        return collect_round(
            Path(cfg.root), scene=cfg.scene, strategy=cfg.demos, round_index=cfg.round, seeds=seeds, checkpoint=None,
            expert=cfg.expert, features=cfg.features(cfg.use_videos), use_videos=cfg.use_videos, num_envs=cfg.num_envs,
            repo_id=f"local/{Path(cfg.root).name}", live=live,
        )


def collect(cfg: CollectConfig) -> dict:
    from lerobot_dagger.loop import collect_round, collection_seed
    from lerobot_dagger.rounds import read_episode_table

    cfg.validate_scene()
    if cfg.root is None or not (Path(cfg.root) / "meta/info.json").exists():
        raise ConfigError(f"--root must be an existing LeRobot dataset (record demos first), got {cfg.root}")
    if cfg.strategy.needs_policy and cfg.checkpoint is None:
        raise ConfigError(f"strategy {cfg.strategy.type!r} needs --checkpoint=<pretrained_model folder>")
    table = read_episode_table(cfg.root)
    round_index = cfg.round if cfg.round is not None else int(table["dagger_round"].max()) + 1 if len(table) else 0
    seeds = [collection_seed(cfg.seed, round_index, i) for i in range(cfg.episodes)]
    with cfg.live_view() as live:
        counts = collect_round(
            Path(cfg.root), scene=cfg.scene, strategy=cfg.strategy, round_index=round_index, seeds=seeds,
            checkpoint=cfg.checkpoint, expert=cfg.expert, features=cfg.features(cfg.use_videos),
            use_videos=cfg.use_videos, num_envs=cfg.num_envs, live=live,
        )
    return counts | {"round": round_index}


def evaluate_checkpoint(cfg: EvalConfig) -> dict:
    from lerobot_dagger.evaluate import evaluate
    from lerobot_dagger.loop import eval_seeds

    cfg.validate_scene()
    if cfg.checkpoint is None:
        raise ConfigError("--checkpoint=<pretrained_model folder> is required")
    result = evaluate(cfg.checkpoint, cfg.scene, eval_seeds(cfg.seed, cfg.episodes), num_envs=cfg.num_envs, device=cfg.device)
    out = {"checkpoint": str(cfg.checkpoint), "task": cfg.task, **result.as_dict()}
    if cfg.output is not None:
        Path(cfg.output).write_text(json.dumps(out, indent=2))
    return out


def _wrapped(fn, config_cls):
    from lerobot.configs import parser

    @parser.wrap()
    def entry(cfg: config_cls):  # noqa: ANN001 - draccus reads the annotation
        print(json.dumps(fn(cfg), indent=2))

    entry.__annotations__["cfg"] = config_cls
    return entry


def record_demos_main() -> int:
    _wrapped(record_demos, RecordDemosConfig)()
    return 0


def collect_main() -> int:
    _wrapped(collect, CollectConfig)()
    return 0


def eval_main() -> int:
    _wrapped(evaluate_checkpoint, EvalConfig)()
    return 0
