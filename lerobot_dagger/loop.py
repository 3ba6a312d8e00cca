"""The DAgger loop: rounds of collect → aggregate → retrain (LeRobot's trainer) → evaluate, with resume.

Round 0 records `initial_demos` expert demonstrations; rounds 1..K roll out the current policy under the
strategy (`bc` records more demonstrations instead: the baseline at an equal label budget). All rounds go into
one LeRobotDataset (`output_dir/dataset`, round index per episode); each round trains on rounds 0..r, warm-started
from round r-1's checkpoint or from scratch, and is evaluated on held-out seeds (the same seeds every round).

Layout of `output_dir`::

    config.json            the resolved config (`--config_path` accepts it)
    dataset/               LeRobotDataset v3 (+ meta/dagger_episodes.parquet, the per-episode table)
    train/round_XX/        LeRobot training run of round XX (checkpoints/last/pretrained_model)
    metrics.jsonl          one JSON object per completed round
    success_vs_labels.png  success (Wilson 95%) vs cumulative expert labels, redrawn after every round
    progress.json          completed rounds and their checkpoints (what `--resume=true` continues from)

Seeds: collection episode i of round r uses `seed·100000 + r·1000 + i`; evaluation episode i uses
`10^9 + seed·100000 + i`, disjoint from every collection seed.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import lerobot.policies  # noqa: F401  (registers the `act`, `diffusion`, ... policy config types for draccus)
from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from tqdm import tqdm

from lerobot_dagger import schema
from lerobot_dagger.collect import ExpertSpec, RolloutSpec, SceneConfig, iter_episodes
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.evaluate import evaluate
from lerobot_dagger.strategies import BCConfig, DAggerConfig, StrategyConfig
from lerobot_dagger.training import TrainingViewConfig

logger = logging.getLogger(__name__)

MAX_EPISODES_PER_ROUND = 1000
EVAL_SEED_OFFSET = 10**9


def collection_seed(base: int, round_index: int, episode: int) -> int:
    if not 0 <= episode < MAX_EPISODES_PER_ROUND:
        raise ConfigError(f"episode index {episode} outside [0, {MAX_EPISODES_PER_ROUND})")
    return base * 100_000 + round_index * 1000 + episode


def eval_seeds(base: int, n: int) -> list[int]:
    return [EVAL_SEED_OFFSET + base * 100_000 + i for i in range(n)]


def _default_policy() -> PreTrainedConfig:
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(
        dim_model=128, dim_feedforward=512, n_heads=4, n_encoder_layers=2, n_decoder_layers=1, n_vae_encoder_layers=2,
        chunk_size=20, n_action_steps=10, optimizer_lr=1e-4, pretrained_backbone_weights=None, push_to_hub=False,
        device="cpu",
    )


@dataclass
class TrainSettings:
    """How each round trains (through `lerobot_dagger.training.train_policy`)."""

    steps: int = 2000
    batch_size: int = 64
    view: TrainingViewConfig = field(default_factory=TrainingViewConfig)
    # Start round r from round r-1's weights (False: from scratch every round).
    warm_start: bool = True
    # Steps of a warm-started round (fine-tuning on the aggregate); None = `steps`. Round 0, and every round
    # when `warm_start` is False, trains `steps` from scratch.
    warm_start_steps: int | None = None
    # LR schedule instead of the policy's preset (ACT: constant LR), e.g. `type: cosine_decay_with_warmup`
    # (LeRobot's config classes; a schedule shorter than its num_decay_steps is scaled to the round's steps).
    scheduler: LRSchedulerConfig | None = None
    # ACT only: train on action chunks relative to the state each starts from (grippers absolute); the
    # checkpoints' processors convert back (`lerobot_dagger.relative_actions`).
    relative_actions: bool = False
    num_workers: int = 0
    log_freq: int = 200


@dataclass
class RunConfig(SceneConfig):
    """`lerobot-dagger run`: the whole loop. Every field can be set in YAML (`--config_path`) or on the CLI.

    The scene fields (task, obs_type, cameras, observation_height/width, episode_length) come from `SceneConfig`.
    """

    output_dir: Path | None = None
    policy: PreTrainedConfig | None = field(default_factory=_default_policy)
    strategy: StrategyConfig = field(default_factory=DAggerConfig)
    expert: ExpertSpec = field(default_factory=ExpertSpec)
    initial_demos: int = 10
    # How the round-0 demonstrations are executed (shared by every strategy), e.g.
    # `--demos.execution_noise_std=0.02` for DART disturbances with clean labels; plain demonstrations by default.
    demos: BCConfig = field(default_factory=BCConfig)
    rounds: int = 2
    episodes_per_round: int = 5
    eval_episodes: int = 20
    train: TrainSettings = field(default_factory=TrainSettings)
    # Parallel environment processes for collection and evaluation.
    num_envs: int = 1
    seed: int = 0
    # Continue a killed run in `output_dir` from its last completed round.
    resume: bool = False
    # Store camera streams as MP4 (True) or PNG images in the parquet files (False).
    use_videos: bool = True
    # Live rerun view of the collection (saved to output_dir/live.rrd when there is no display).
    viz: bool = False

    def validate(self) -> None:
        if self.output_dir is None:
            raise ConfigError("output_dir is required (--output_dir=PATH)")
        self.validate_scene()
        if self.policy is None:
            raise ConfigError("a policy is required (--policy.type=act or diffusion)")
        for name in ("initial_demos", "episodes_per_round", "eval_episodes", "num_envs"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.rounds < 0:
            raise ConfigError(f"rounds must be >= 0, got {self.rounds}")
        if max(self.initial_demos, self.episodes_per_round) > MAX_EPISODES_PER_ROUND:
            raise ConfigError(f"at most {MAX_EPISODES_PER_ROUND} episodes per round")
        if self.train.steps < 1 or self.train.batch_size < 1:
            raise ConfigError(f"train.steps and train.batch_size must be >= 1, got {self.train.steps}, {self.train.batch_size}")
        if self.train.warm_start_steps is not None and self.train.warm_start_steps < 1:
            raise ConfigError(f"train.warm_start_steps must be None or >= 1, got {self.train.warm_start_steps}")
        self.demos.validate()
        self.strategy.validate()

    def features(self, use_videos: bool | None = None) -> dict[str, dict]:
        return super().features(self.use_videos if use_videos is None else use_videos)


def save_config(cfg: RunConfig, path: Path) -> None:
    """Write `cfg` as JSON (enum fields of LeRobot's policy configs do not round-trip through YAML)."""
    with draccus.config_type("json"), open(path, "w") as f:
        draccus.dump(cfg, f, indent=2)


def load_config(path: Path, args: list[str] | None = None) -> RunConfig:
    with draccus.config_type("json" if Path(path).suffix == ".json" else "yaml"):
        return draccus.parse(RunConfig, config_path=path, args=args or [])


# ------------------------------------------------------------------------------------------------ collection
def collect_round(
    dataset_root: Path,
    *,
    scene: SceneConfig,
    strategy: StrategyConfig,
    round_index: int,
    seeds: list[int],
    checkpoint: str | None,
    expert: ExpertSpec = ExpertSpec(),
    features: dict | None = None,
    use_videos: bool = True,
    num_envs: int = 1,
    repo_id: str = "local/dagger",
    live=None,
) -> dict:
    """Roll out `seeds` under `strategy` and append them to the dataset as round `round_index`.

    Creates the dataset if needed (with `features`); an existing one must have the same features/fps. Seeds
    whose episode of this round is already recorded are skipped (so an interrupted round resumes). Returns the
    round's counts (episodes, frames, labels, interventions, ...). `live` (a `rerun_view.LiveView`) shows the
    frames as they are recorded (streamed step by step with one env process, per finished episode with more).
    """
    from lerobot_dagger.envs.aloha.tasks import get_task
    from lerobot_dagger.recorder import DaggerRecorder, EpisodeMeta
    from lerobot_dagger.rounds import checkpoint_hash, read_episode_table

    task = get_task(scene.task)
    if (dataset_root / "meta/info.json").exists():
        table = read_episode_table(dataset_root)
        done = set(table.loc[table["dagger_round"] == round_index, "seed"].dropna().astype(int))
        recorder = DaggerRecorder.open(dataset_root, features=features, fps=50, robot_type="aloha", task=task.instruction)
    else:
        if features is None:
            raise ConfigError(f"no dataset at {dataset_root} and no features to create one")
        done = set()
        recorder = DaggerRecorder.create(
            dataset_root, repo_id=repo_id, fps=50, features=features, robot_type="aloha", task=task.instruction,
            use_videos=use_videos,
        )
    todo = [s for s in seeds if s not in done]
    spec = RolloutSpec(scene=scene, strategy=strategy, round_index=round_index, expert=expert,
                       checkpoint=checkpoint, features=recorder.features)
    ckpt_hash = checkpoint_hash(checkpoint) if checkpoint else None
    from lerobot_dagger.strategies import make_strategy

    params = make_strategy(strategy, round_index).episode_params()
    live_meta = {"round": round_index, "strategy": strategy.type, "params": params, "task": task.instruction}
    stream = live is not None and num_envs == 1

    def on_frame(frame, step):
        if step == 0:
            live.start_episode(live_meta)
        live.log_frame(frame, step)

    with recorder:
        for result in tqdm(iter_episodes(spec, todo, num_envs, on_frame=on_frame if stream else None), total=len(todo),
                           desc=f"round {round_index} collect ({strategy.type})", unit="ep"):
            if live is not None and not stream:
                for step, frame in enumerate(result.frames):
                    on_frame(frame, step)
            if live is not None:
                live.end_episode(result.success)
            if not result.frames:  # diverged on its first step: nothing to keep
                logger.warning("seed %d: no frames recorded (simulation unstable at step 0)", result.seed)
                continue
            for frame in result.frames:
                recorder.add_frame(frame)
            recorder.save_episode(EpisodeMeta(
                round=round_index, strategy=strategy.type, strategy_params=params, checkpoint_path=checkpoint,
                checkpoint_hash=ckpt_hash, seed=result.seed, success=result.success,
                extra={"unstable": True} if result.unstable else {},
            ))
    table = read_episode_table(dataset_root)
    rows = table[table["dagger_round"] == round_index]
    return {
        "episodes": len(rows), "frames": int(rows["length"].sum()),
        "expert_labels": int(rows["n_expert_labels"].sum()), "expert_time_steps": int(rows["expert_steps"].sum()),
        "interventions": int(rows["n_interventions"].sum()), "context_switches": int(rows["n_context_switches"].sum()),
        "collect_successes": int(rows["success"].fillna(False).astype(bool).sum()),
    }


# ------------------------------------------------------------------------------------------------------ loop
def _read_progress(out: Path) -> dict:
    path = out / "progress.json"
    return json.loads(path.read_text()) if path.exists() else {"completed_rounds": [], "checkpoints": {}}


def _write_progress(out: Path, progress: dict) -> None:
    tmp = out / "progress.json.tmp"
    tmp.write_text(json.dumps(progress, indent=2))
    tmp.replace(out / "progress.json")  # atomic: a kill leaves the old or the new file, never half of one


def run(cfg: RunConfig) -> Path:
    """Run (or resume) the loop; returns `output_dir`. See the module docstring for the layout."""
    from lerobot_dagger.plots import plot_runs
    from lerobot_dagger.training import train_policy

    cfg.validate()
    out = Path(cfg.output_dir)
    if out.exists() and any(out.iterdir()) and not cfg.resume:
        raise FileExistsError(f"{out} exists; pass --resume=true to continue it or choose another --output_dir")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.json")
    progress = _read_progress(out)
    dataset_root = out / "dataset"
    features = cfg.features()
    live = None
    if cfg.viz:
        from lerobot_dagger.rerun_view import LiveView

        live = LiveView(f"lerobot_dagger/{cfg.task}", save_path=out / "live.rrd", spawn=True)
    cumulative_labels = 0
    metrics_path = out / "metrics.jsonl"
    if metrics_path.exists():  # rows of completed rounds only (a row is written after its round completes)
        rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
        rows = [r for r in rows if r["round"] in progress["completed_rounds"]]
        metrics_path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        cumulative_labels = max((r["cumulative_expert_labels"] for r in rows), default=0)
    checkpoint = None
    for r in range(cfg.rounds + 1):
        if r in progress["completed_rounds"]:
            checkpoint = progress["checkpoints"][str(r)]
            continue
        strategy = cfg.demos if r == 0 else cfg.strategy
        n = cfg.initial_demos if r == 0 else cfg.episodes_per_round
        seeds = [collection_seed(cfg.seed, r, i) for i in range(n)]
        counts = collect_round(
            dataset_root, scene=cfg.scene, strategy=strategy, round_index=r, seeds=seeds,
            checkpoint=checkpoint if strategy.needs_policy else None, expert=cfg.expert, features=features,
            use_videos=cfg.use_videos, num_envs=cfg.num_envs, repo_id=f"local/{out.name}",
            live=live,
        )
        train_dir = out / "train" / f"round_{r:02d}"
        if train_dir.exists():  # a kill during training: retrain the round from its start (deterministic)
            shutil.rmtree(train_dir)
        init = checkpoint if (cfg.train.warm_start and checkpoint) else None
        steps = cfg.train.steps if init is None or cfg.train.warm_start_steps is None else cfg.train.warm_start_steps
        t0 = time.perf_counter()
        result = train_policy(
            dataset_root, repo_id=f"local/{out.name}", policy=cfg.policy, output_dir=train_dir,
            steps=steps, batch_size=cfg.train.batch_size, rounds=list(range(r + 1)), view=cfg.train.view,
            init_from=init, seed=cfg.seed, num_workers=cfg.train.num_workers, log_freq=cfg.train.log_freq,
            scheduler=cfg.train.scheduler, relative_actions=cfg.train.relative_actions,
        )
        train_seconds = time.perf_counter() - t0
        checkpoint = str(result.checkpoint_dir)
        ev = evaluate(checkpoint, cfg.scene, eval_seeds(cfg.seed, cfg.eval_episodes), num_envs=cfg.num_envs)
        cumulative_labels += counts["expert_labels"]
        row = {
            "run": out.name, "strategy": cfg.strategy.type, "round": r, "round_strategy": strategy.type,
            **ev.as_dict(), "cumulative_expert_labels": cumulative_labels, **counts,
            "train_steps": result.steps, "train_seconds": round(train_seconds, 2), "train_loss": result.final_loss,
            "checkpoint": checkpoint,
        }
        with metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        progress["completed_rounds"].append(r)
        progress["checkpoints"][str(r)] = checkpoint
        _write_progress(out, progress)
        plot_runs([metrics_path], out / "success_vs_labels.png")
        logger.info("round %d: success %.2f [%.2f, %.2f], %d cumulative labels", r, ev.success_rate, ev.ci_low, ev.ci_high, cumulative_labels)
    if live is not None:
        live.close()
    return out


def main() -> int:
    from lerobot.configs import parser

    @parser.wrap()
    def _main(cfg: RunConfig):
        out = run(cfg)
        progress = _read_progress(out)
        last = progress["checkpoints"][str(max(progress["completed_rounds"]))]
        print(f"dataset:     {out / 'dataset'}")
        print(f"metrics:     {out / 'metrics.jsonl'}")
        print(f"plot:        {out / 'success_vs_labels.png'}")
        print(f"checkpoints: {out / 'train'} (last: {last})")
        for line in (out / "metrics.jsonl").read_text().splitlines():
            m = json.loads(line)
            print(f"  round {m['round']}: success {m['success_rate']:.2f} [{m['success_ci_low']:.2f}, "
                  f"{m['success_ci_high']:.2f}] over {m['n_eval_episodes']} eps, {m['cumulative_expert_labels']} labels")

    _main.__annotations__["cfg"] = RunConfig  # string annotations (PEP 563) are not resolved by parser.wrap
    _main()
    return 0


__all__ = ["RunConfig", "TrainSettings", "collect_round", "run", "main"]
