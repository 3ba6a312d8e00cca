"""Train a policy on DAgger data through LeRobot's own trainer (`lerobot.scripts.lerobot_train.train`).

The policies stay stock `act` / `diffusion` (checkpoints load with plain LeRobot); what changes is *which* frames
the trainer sees and *which* chunk targets count in the loss (`training_view`). `train_policy` puts the view and
its sampler in place of the trainer's own for one call (`lerobot_compat.trainer.trainer_hooks`), and, with
`relative_actions`, adds LeRobot's relative / absolute action steps to the policy's processors.

Entry points: `train_policy(...)` (Python) and `lerobot-dagger train ...` (`commands`).
"""

from __future__ import annotations

import copy
import json
import logging
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.schedulers import LRSchedulerConfig

from lerobot_dagger.checkpoints import resolve_checkpoint
from lerobot_dagger.config import TrainSettings
from lerobot_dagger.errors import CheckpointNotFoundError, ConfigError, DatasetMismatchError, DatasetNotFoundError
from lerobot_dagger.integrity import check_readable
from lerobot_dagger.lerobot_compat.trainer import plain_argv, trainer_hooks, video_backend
from lerobot_dagger.provenance import episodes_for_rounds as select_rounds
from lerobot_dagger.provenance import read_episode_table
from lerobot_dagger.relative_actions import add_relative_steps, checkpoint_uses_relative_actions
from lerobot_dagger.schema import ACTION, DAGGER_ROUND
from lerobot_dagger.training_view import TrainingView, WeightedFrameSampler

logger = logging.getLogger(__name__)

#: The training's full LeRobot `TrainPipelineConfig`, written once into the run folder.
TRAIN_CONFIG = "train_config.json"


@dataclass(frozen=True)
class TrainResult:
    """What a `train_policy` call produced.

    Attributes:
        checkpoint_dir: the final checkpoint's `pretrained_model` folder (load it with
            `ACTPolicy.from_pretrained(checkpoint_dir)` / `DiffusionPolicy.from_pretrained(...)`); its parent is
            `<output_dir>/checkpoints/<step>` (also reachable as `checkpoints/last`).
        steps: optimizer steps run in this call.
        seconds: wall-clock seconds of the `lerobot_train.train` call (dataset loading and saving included).
        final_loss: mean training loss (the policy's own loss, normalized units) over the last
            min(10, steps) steps.
        losses: the training loss of every step of this call, in order.
        num_frames: frames in the training set (selected rounds), before mode/weight selection.
        num_sampled_frames: frames with a positive sampling weight.
    """

    checkpoint_dir: Path
    steps: int
    seconds: float
    final_loss: float
    losses: tuple[float, ...] = ()
    num_frames: int = 0
    num_sampled_frames: int = 0



def check_dataset_root(root: Path) -> None:
    if not (root / "meta" / "info.json").is_file():
        raise DatasetNotFoundError(f"No LeRobot dataset at {root} (missing {root / 'meta' / 'info.json'})")
    if not any((root / "data").rglob("*.parquet")):
        raise DatasetNotFoundError(f"Dataset at {root} has no data files under {root / 'data'} (not finalized?)")
    check_readable(root)  # a torn or truncated file: point to `lerobot-dagger repair`, not a raw arrow error



def training_episodes(dataset_root: str | Path, rounds: Sequence[int] | None) -> list[int] | None:
    """Episode indices of `dataset_root` whose `dagger_round` is in `rounds` (sorted); None if `rounds` is None.

    Uses the dataset's episode table (`provenance.read_episode_table`: the sidecar, or the table derived
    from the per-frame columns when there is none). Raises `DatasetMismatchError` if the dataset has
    no `dagger_round` column and `ConfigError` (naming the rounds present) if no episode matches.
    """
    if rounds is None:
        return None
    root = Path(dataset_root)
    check_dataset_root(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    if DAGGER_ROUND not in info["features"]:
        raise DatasetMismatchError(
            f"Dataset {root} has no {DAGGER_ROUND!r} column; cannot select rounds {list(rounds)}"
        )
    with warnings.catch_warnings():  # a dataset without the sidecar: the table derived from the frames is exact
        warnings.simplefilter("ignore")
        table = read_episode_table(root)
    selected = select_rounds(table, rounds)
    if not selected:
        present = sorted({int(r) for r in table["dagger_round"]})
        raise ConfigError(
            f"rounds={sorted({int(r) for r in rounds})} selects no episode of {root}; rounds present: {present}"
        )
    return selected


def make_train_config(
    dataset_root: Path,
    *,
    repo_id: str,
    policy: PreTrainedConfig,
    output_dir: Path,
    steps: int,
    batch_size: int,
    episodes: list[int] | None,
    seed: int,
    num_workers: int,
    log_freq: int,
    save_freq: int,
    job_name: str | None = None,
    scheduler: LRSchedulerConfig | None = None,
):
    """The `TrainPipelineConfig` `train_policy` hands to LeRobot: local root, no env eval, no Hub, no wandb.

    Exposed so that a stock `lerobot_train.train(cfg)` run (e.g. the speed benchmark's baseline) uses exactly
    the same settings. `policy` is used as is (set `push_to_hub=False` on it yourself). `scheduler` (a LeRobot
    `LRSchedulerConfig`) replaces the policy's scheduler preset (ACT has none: a constant LR) and keeps its
    optimizer preset (`use_policy_training_preset=False` with `policy.get_optimizer_preset()`).
    """
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    presets = {}
    if scheduler is not None:
        presets = dict(use_policy_training_preset=False, optimizer=policy.get_optimizer_preset(), scheduler=scheduler)
    return TrainPipelineConfig(
        **presets,
        dataset=DatasetConfig(
            repo_id=repo_id, root=str(dataset_root), episodes=episodes, video_backend=video_backend()
        ),
        policy=policy,
        output_dir=Path(output_dir),
        job_name=job_name,
        seed=seed,
        num_workers=num_workers,
        batch_size=batch_size,
        steps=steps,
        env_eval_freq=0,  # sim evaluation is the caller's business (lerobot_dagger's own eval loop)
        log_freq=log_freq,
        save_freq=save_freq,
        save_checkpoint=True,
    )


def train_policy(
    dataset_root: str | Path,
    *,
    policy: PreTrainedConfig,
    output_dir: str | Path,
    settings: TrainSettings,
    repo_id: str = "local/dagger",
    rounds: list[int] | None = None,
    init_from: str | Path | None = None,
    seed: int = 0,
    episode_weights: dict[int, float] | None = None,
) -> TrainResult:
    """Train `policy` on a local LeRobot dataset with LeRobot's own trainer and an intervention-aware view.

    Args:
        dataset_root: folder of the LeRobotDataset v3 (holding meta/, data/); read offline, never downloaded.
        policy: a stock policy config, e.g. `ACTConfig(...)` / `DiffusionConfig(...)`. Copied, never mutated;
            `push_to_hub` is forced to False. Its `device` decides where training runs.
        output_dir: run folder; must not exist. Checkpoints go to `<output_dir>/checkpoints/<step>/`.
        settings: steps (`settings.steps_for(init_from is not None)`), batch size, view, scheduler, relative
            actions, workers, logging (`config.TrainSettings`; `mode` is the loop's business).
        repo_id: the dataset's repo id (a label; nothing is fetched).
        rounds: train only on episodes whose `dagger_round` is in this list; None = all episodes.
        init_from: warm start: a checkpoint (anything `checkpoints.resolve_checkpoint` accepts). Weights and
            processors come from it, the normalization stats are replaced by this dataset's `meta/stats.json`
            (LeRobot's behaviour for a non-resume run); the optimizer starts fresh. Its policy type must equal
            `policy.type`, its architecture must match `policy` and its `relative_actions` setting `settings`'.
        seed: seeds LeRobot's `set_seed` (weights init, dropout, VAE noise) and the sampler order.
        episode_weights: episode index → sampling-weight multiplier (e.g. bootstrap counts for an ensemble
            member; episodes not named get 0); None = every episode 1.

    Returns:
        `TrainResult` with the final `pretrained_model` folder, steps, seconds and the training loss.

    Raises:
        DatasetNotFoundError: no dataset at `dataset_root`.
        CheckpointNotFoundError: `init_from` holds no checkpoint.
        ConfigError: a bad setting (steps, batch size, rounds that select nothing, policy type mismatch).
        DatasetMismatchError: the mode / rounds need columns the dataset lacks.
        FileExistsError: `output_dir` exists.
    """
    import lerobot.scripts.lerobot_train as lt

    settings.validate()
    root = Path(dataset_root).expanduser().resolve()
    output_dir = Path(output_dir).expanduser().resolve()
    check_dataset_root(root)
    if not isinstance(policy, PreTrainedConfig):
        raise ConfigError(f"policy={policy!r} is invalid; expected a lerobot PreTrainedConfig (e.g. ACTConfig)")
    if output_dir.exists():
        raise FileExistsError(f"output_dir {output_dir} already exists; pick a new folder per training run")
    episodes = training_episodes(root, rounds)
    policy = _prepared_policy(policy, settings, init_from)
    steps = settings.steps_for(init_from is not None)
    cfg = make_train_config(
        root,
        repo_id=repo_id,
        policy=policy,
        output_dir=output_dir,
        steps=steps,
        batch_size=settings.batch_size,
        episodes=episodes,
        seed=seed,
        num_workers=settings.num_workers,
        log_freq=settings.log_freq,
        save_freq=settings.save_freq,
        job_name=f"dagger_{policy.type}_{settings.view.mode}",
        scheduler=settings.scheduler,
    )
    logger.info(
        "Training %s on %s (rounds=%s, %s episodes), mode=%s, %d steps × batch %d → %s (config: %s)",
        policy.type,
        root,
        rounds,
        "all" if episodes is None else len(episodes),
        settings.view.mode,
        steps,
        settings.batch_size,
        output_dir,
        output_dir / TRAIN_CONFIG,
    )
    t0 = time.perf_counter()
    try:
        with plain_argv(), _hooks(settings, episode_weights) as state:
            lt.train(cfg)
    finally:  # the whole config once, in a file of the run (the trainer's log dump is filtered out)
        output_dir.mkdir(parents=True, exist_ok=True)
        (output_dir / TRAIN_CONFIG).write_text(json.dumps(cfg.to_dict(), indent=2, default=str))
    seconds = time.perf_counter() - t0

    checkpoint_dir = (output_dir / "checkpoints" / "last" / "pretrained_model").resolve()
    if not (checkpoint_dir / "model.safetensors").is_file():
        raise CheckpointNotFoundError(f"Training finished but wrote no checkpoint at {checkpoint_dir}")
    losses = tuple(state.losses)
    tail = losses[-min(10, len(losses)) :] if losses else (float("nan"),)
    result = TrainResult(
        checkpoint_dir=checkpoint_dir,
        steps=len(losses),
        seconds=seconds,
        final_loss=float(np.mean(tail)),
        losses=losses,
        num_frames=len(state.view) if state.view is not None else 0,
        num_sampled_frames=len(state.sampler) if state.sampler is not None else 0,
    )
    logger.info(
        "Trained %d steps in %.1f s (%.2f steps/s), final loss %.4f → %s",
        result.steps,
        seconds,
        result.steps / max(seconds, 1e-9),
        result.final_loss,
        checkpoint_dir,
    )
    return result


def _prepared_policy(policy: PreTrainedConfig, settings: TrainSettings, init_from) -> PreTrainedConfig:
    """A copy of `policy` set up for this training (warm start path, no Hub push), after the compatibility checks."""
    policy = copy.deepcopy(policy)  # make_policy writes input/output features into it
    policy.push_to_hub = False  # the default True would push (and fail without repo_id) at the end of train()
    policy.pretrained_path = None
    relative = settings.relative_actions
    if init_from is not None:
        ckpt = resolve_checkpoint(init_from)
        ckpt_type = json.loads((ckpt / "config.json").read_text()).get("type")
        if ckpt_type != policy.type:
            raise ConfigError(
                f"init_from={str(ckpt)!r} holds a {ckpt_type!r} policy but policy.type is {policy.type!r}"
            )
        if checkpoint_uses_relative_actions(ckpt) != relative:
            raise ConfigError(
                f"init_from={str(ckpt)!r} was trained with relative_actions={not relative} but "
                f"relative_actions={relative}; a warm start keeps the checkpoint's action representation"
            )
        policy.pretrained_path = ckpt
    ensembling = getattr(policy, "temporal_ensemble_coeff", None)
    if relative and (policy.type != "act" or ensembling is not None):
        raise ConfigError(
            f"relative_actions=True needs an ACT policy without temporal ensembling (chunks are executed whole); got "
            f"policy.type={policy.type!r}, temporal_ensemble_coeff={ensembling}"
        )
    if (
        policy.type == "diffusion"
        and settings.view.masks_unlabeled
        and not getattr(policy, "do_mask_loss_for_padding", False)
    ):
        logger.warning(
            "Diffusion with mode=%r and do_mask_loss_for_padding=False: targets past a labelled segment are "
            "trained on (as repeated last labels); set policy.do_mask_loss_for_padding=True to mask them",
            settings.view.mode,
        )
    return policy


def _hooks(settings: TrainSettings, episode_weights: dict[int, float] | None = None):
    """The trainer hooks of one training: the view, its weighted sampler and (optionally) the relative steps."""
    view_config = settings.view

    def make_view(dataset) -> TrainingView:
        return TrainingView(dataset, view_config, relative_actions=settings.relative_actions)

    def make_sampler(view: TrainingView, drop_first: int, drop_last: int, seed: int) -> WeightedFrameSampler:
        weights = view.frame_weights(drop_first, drop_last)
        if episode_weights is not None:
            weights = weights * np.array([episode_weights.get(int(e), 0.0) for e in view.episode_index])
        sampler = WeightedFrameSampler(weights, seed=seed)
        logger.info(
            "lerobot-dagger view: mode=%s, %d of %d frames sampled (weights min %.3g max %.3g)",
            view_config.mode,
            len(sampler),
            len(weights),
            weights[weights > 0].min(),
            weights.max(),
        )
        return sampler

    def relative_steps(preprocessor, postprocessor, view: TrainingView) -> None:
        add_relative_steps(preprocessor, postprocessor, view.meta.features[ACTION]["names"])

    return trainer_hooks(make_view, make_sampler, relative_steps if settings.relative_actions else None)
