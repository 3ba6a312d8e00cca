"""One settings object per stage of the workflow: scene, collection, training, evaluation.

The commands' configs (`commands`, `loop.RunConfig`) compose these, so a field means the same thing, with the same
default, wherever it appears: `--scene.task=insertion`, `--collection.num_envs=2`, `--train.steps=3000`,
`--eval.episodes=200`. Each has a `validate()` that raises `ConfigError` naming the field, the value and what is
accepted, and is called before anything is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.schedulers import LRSchedulerConfig

from lerobot_dagger import envs, schema
from lerobot_dagger.errors import ConfigError

#: Observation types a scene records (`envs` also has "pixels", which has no joint state for the policy).
OBS_TYPES = ("state", "pixels_agent_pos")
#: Training view modes (`TrainingViewConfig.mode`).
VIEW_MODES = ("all", "labels", "weighted", "all_weighted")
#: How the loop trains rounds >= 1 (`TrainSettings.mode`).
TRAIN_MODES = ("finetune", "retrain", "residual")


def _require(ok: bool, name: str, value, expected: str) -> None:
    if not ok:
        raise ConfigError(f"{name}={value!r} is invalid; expected {expected}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass
class SceneSettings:
    """Which scene and which observations (the same for collection, training data and evaluation)."""

    # "transfer_cube" | "insertion"
    task: str = "transfer_cube"
    # "state" (joints + object poses) | "pixels_agent_pos" (joints + images of `cameras`)
    obs_type: str = "state"
    # Cameras of "pixels_agent_pos" (a subset of top, angle, front_close, left_wrist, right_wrist).
    cameras: list[str] = field(default_factory=lambda: ["top"])
    # Image height of every camera (px), "pixels_agent_pos" only.
    observation_height: int = 480
    # Image width of every camera (px), "pixels_agent_pos" only.
    observation_width: int = 640
    # Control steps per episode (50 Hz); the evaluation budget is the same for every strategy.
    episode_length: int = envs.EPISODE_LENGTH
    # Also observe and record the actuator forces (`observation.effort`, the env's `agent_effort`), e.g. as the
    # force input of a residual head (`--train.residual.use_effort=true`).
    effort: bool = False

    def validate(self) -> None:
        if self.task not in envs.TASKS:
            raise ConfigError(f"Unknown task {self.task!r}; expected one of {sorted(envs.TASKS)}")
        _require(self.obs_type in OBS_TYPES, "scene.obs_type", self.obs_type, f"one of {list(OBS_TYPES)}")
        unknown = [c for c in self.cameras if c not in envs.CAMERAS]
        if unknown:
            raise ConfigError(f"Unknown camera(s) {unknown}; expected a subset of {list(envs.CAMERAS)}")
        for name in ("observation_height", "observation_width", "episode_length"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 1, f"scene.{name}", value, "an integer >= 1")

    def copy(self) -> SceneSettings:
        """A plain copy (what worker processes receive to rebuild the env)."""
        return SceneSettings(**{f.name: getattr(self, f.name) for f in fields(SceneSettings)})

    def make_env(self):
        """The Gymnasium env of this scene (`lerobot_dagger.envs.make_env`)."""
        options = {"effort": True} if self.effort else {}
        if self.obs_type != "state":
            options |= dict(cameras=tuple(self.cameras), observation_height=self.observation_height,
                            observation_width=self.observation_width)
        return envs.make_env(self.task, obs_type=self.obs_type, max_episode_steps=self.episode_length, **options)

    @property
    def instruction(self) -> str:
        """The task's language instruction (the dataset's task string)."""
        return envs.get_task(self.task).instruction

    def features(self, use_videos: bool = True) -> dict[str, dict]:
        """Recorder features: the observations of this scene plus the DAgger columns."""
        if self.obs_type == "state":
            env_dim = envs.get_task(self.task).env_state_dim
            return schema.observation_features(env_dim, effort=self.effort) | schema.dagger_features()
        cams = dict.fromkeys(self.cameras, (self.observation_height, self.observation_width))
        observed = schema.observation_features(None, cams, effort=self.effort, use_videos=use_videos)
        return observed | schema.dagger_features()


@dataclass(frozen=True)
class ExpertSettings:
    """The simulated operator (`lerobot_dagger.envs.make_expert`): a clean scripted expert by default."""

    # Gaussian noise (std, rad) on the expert's executed actions; labels stay clean.
    noise_std: float = 0.0
    # Reaction delay (control steps).
    delay_steps: int = 0
    # < 1: slower, less precise moves.
    skill: float = 1.0
    # Labels that push friction-stalled shoulder / elbow joints a full dead band.
    break_friction: bool = False
    # Consistent labels at the grasp's thresholds (a closing grip keeps closing, a descent keeps descending).
    grasp_hysteresis: bool = False

    def validate(self) -> None:
        _require(math.isfinite(self.noise_std) and self.noise_std >= 0, "expert.noise_std", self.noise_std,
                 "a number >= 0")
        _require(_is_int(self.delay_steps) and self.delay_steps >= 0, "expert.delay_steps", self.delay_steps,
                 "an integer >= 0")
        _require(0 < self.skill <= 1, "expert.skill", self.skill, "a number in (0, 1]")

    def make(self, task: str):
        """The expert of `task` with these options (its noise reseeded per episode by the rollout)."""
        return envs.make_expert(task, noise_std=self.noise_std, delay_steps=self.delay_steps, skill=self.skill,
                                seed=0, break_friction=self.break_friction, grasp_hysteresis=self.grasp_hysteresis)


@dataclass
class CollectionSettings:
    """How episodes are collected into a dataset (demonstrations and correction rounds alike)."""

    expert: ExpertSettings = field(default_factory=ExpertSettings)
    # Control steps recorded after the first success (the env terminates there), never past episode_length.
    # Without them a transfer-cube demo ends at the first touch of the handover and the receiving gripper's
    # closing is hardly ever labelled. Evaluation always stops at the first success.
    post_success_steps: int = 50
    # Parallel env processes (each episode depends only on its seed: the data are the same for any number).
    num_envs: int = 1
    # Store camera streams as MP4 (True) or PNG images in the parquet files (False).
    use_videos: bool = True
    # Live rerun view of the frames as they are recorded (saved to a .rrd file when there is no display).
    viz: bool = False

    def validate(self) -> None:
        self.expert.validate()
        _require(_is_int(self.post_success_steps) and self.post_success_steps >= 0, "collection.post_success_steps",
                 self.post_success_steps, "an integer >= 0")
        _require(_is_int(self.num_envs) and self.num_envs >= 1, "collection.num_envs", self.num_envs,
                 "an integer >= 1")


#: Teleop input devices (`teleop.devices`).
TELEOP_DEVICES = ("keyboard", "gamepad", "spacemouse", "scripted")
VIEWER_MODES = ("auto", "on", "off")


@dataclass
class TeleopSettings:
    """A person at the controls (`lerobot-dagger teleop`, `teleop.session`)."""

    # keyboard | gamepad | spacemouse (extra: pip install "lerobot-dagger[teleop]") | scripted (--teleop.events).
    device: str = "keyboard"
    # The scripted device's events: a JSON list of {"step", "event"} / {"step", "move", "gripper", "steps"}.
    events: Path | None = None
    # The arm driven first (left | right); the keyboard's `a` switches (LeRobot's gamepad mapping has no free
    # button: a gamepad drives this arm).
    arm: str = "left"
    # Metres per control step at full deflection (0.004 m at 50 Hz = 0.2 m/s).
    step_size: float = 0.004
    # Radians per control step at full deflection (SpaceMouse twists).
    rotation_step: float = 0.02
    # Normalized gripper opening per control step of a gripper command.
    gripper_step: float = 0.05
    # Steps over which the executed action moves from the last human action to the policy's at hand-back.
    handover_steps: int = 10
    # Pace the scene at its 50 Hz in wall time (off: as fast as it computes; scripted sessions, tests).
    realtime: bool = True
    # > 1 slows the scene down (2.0: half speed) for people who need it.
    slow_motion: float = 1.0
    # MuJoCo's passive viewer window: auto (when a display exists), on, off.
    viewer: str = "auto"

    def validate(self) -> None:
        _require(self.device in TELEOP_DEVICES, "teleop.device", self.device, f"one of {list(TELEOP_DEVICES)}")
        _require(self.viewer in VIEWER_MODES, "teleop.viewer", self.viewer, f"one of {list(VIEWER_MODES)}")
        _require(self.arm in ("left", "right"), "teleop.arm", self.arm, "'left' or 'right'")
        for name in ("step_size", "rotation_step", "gripper_step"):
            value = getattr(self, name)
            _require(isinstance(value, (int, float)) and math.isfinite(value) and value > 0, f"teleop.{name}",
                     value, "a finite number > 0")
        _require(_is_int(self.handover_steps) and self.handover_steps >= 0, "teleop.handover_steps",
                 self.handover_steps, "an integer >= 0")
        _require(isinstance(self.slow_motion, (int, float)) and 1 <= self.slow_motion <= 100, "teleop.slow_motion",
                 self.slow_motion, "a number in [1, 100]")
        _require(self.device != "scripted" or self.events is None or Path(self.events).is_file(), "teleop.events",
                 self.events, "an existing JSON file")


@dataclass
class CostSettings:
    """One expert-cost model for every strategy (`--cost.*`, Sekhari et al.'s "Stagger" seed): what expert effort
    costs, in units of one isolated state query.

    An episode's cost is `state_query · q + trajectory_factor · (labels − q)`, with `labels` its expert-labelled
    frames and `q` those that were isolated state queries (the label-budget strategies' queried states). Every other
    label is part of a trajectory the expert drove or annotated and costs the discounted `trajectory_factor` per
    frame: a demonstration (`bc`, round 0), the labels of a β-DAgger rollout, a takeover's frames (`hg_dagger` and
    the gated strategies), and the continuation of a queried state's action chunk.
    """

    # The cost of one isolated state query (the unit).
    state_query: float = 1.0
    # C: the cost of one frame of a trajectory, relative to a state query (a demonstration is cheaper per state).
    trajectory_factor: float = 0.2

    def validate(self) -> None:
        for name in ("state_query", "trajectory_factor"):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and math.isfinite(value) and value > 0
            _require(ok, f"cost.{name}", value, "a finite number > 0")

    def cost(self, labels: int, state_queries: int = 0) -> float:
        """The cost of `labels` expert-labelled frames of which `state_queries` were isolated state queries."""
        if not 0 <= state_queries <= labels:
            raise ValueError(f"state_queries={state_queries} must be in [0, labels={labels}]")
        return self.state_query * state_queries + self.trajectory_factor * (labels - state_queries)


@dataclass
class TrainingViewConfig:
    """Which frames the trainer samples and which chunk targets count in the loss (`training_view`).

    Modes:
        "all": every frame, uniformly (stock LeRobot behaviour; `action` as recorded, padding only past the
            episode end).
        "labels": only frames whose `action` is an expert label (`expert_labeled`) or a demonstrator's action
            imported from another tool's dataset (`control_source=dataset`, `adoption`), uniformly; in each sampled
            chunk, targets outside the contiguous labelled run containing the frame are padding
            (`action_is_pad=True`), e.g. a 7-frame correction trained with chunk 20 contributes 7, 6, ... valid
            targets, never the autonomous actions that followed it.
        "weighted": the frames and masks of "labels", sampled with replacement with weight
            `onset_weight` for the `onset_window` frames starting at each correction onset (a False→True edge
            of `intervention` inside an episode, as CR-DAgger oversamples correction starts; frame 0 of an
            episode is never an onset: nothing was being corrected), and, if `recency_decay` is set, a factor
            `recency_decay ** (newest_round - round)` per episode (newest round in the training set = 1).
        "all_weighted": every frame with the targets of "all" (no masks), the onset windows weighted as in
            "weighted": a residual head's data, where frames without a correction are zero-residual labels.
    """

    # One of VIEW_MODES.
    mode: str = "all"
    # Sampling weight multiplier in the onset window ("weighted"), > 0.
    onset_weight: float = 4.0
    # Frames from the onset (inclusive) that get `onset_weight` ("weighted"), >= 1.
    onset_window: int = 10
    # Per-round decay in (0, 1] ("weighted" only); None = no recency weighting.
    recency_decay: float | None = None

    def __post_init__(self) -> None:
        _require(self.mode in VIEW_MODES, "TrainingViewConfig.mode", self.mode, f"one of {list(VIEW_MODES)}")
        ok = isinstance(self.onset_weight, (int, float)) and math.isfinite(self.onset_weight) and self.onset_weight > 0
        _require(ok, "TrainingViewConfig.onset_weight", self.onset_weight, "a finite number > 0")
        _require(_is_int(self.onset_window) and self.onset_window >= 1, "TrainingViewConfig.onset_window",
                 self.onset_window, "an integer >= 1")
        if self.recency_decay is not None:
            ok = isinstance(self.recency_decay, (int, float)) and 0 < self.recency_decay <= 1
            _require(ok, "TrainingViewConfig.recency_decay", self.recency_decay, "None or a number in (0, 1]")
            if self.mode != "weighted":
                raise ConfigError(
                    f"TrainingViewConfig.recency_decay={self.recency_decay!r} needs mode='weighted' "
                        f"(mode={self.mode!r})"
                )

    @property
    def masks_unlabeled(self) -> bool:
        """True when targets outside the labelled run are padding (modes "labels" and "weighted")."""
        return self.mode in ("labels", "weighted")


def default_residual() -> PreTrainedConfig:
    """The residual head of `--train.mode=residual` on an ACT base (CR-DAgger's reference sizes)."""
    from lerobot_dagger.policies.act_residual.configuration_act_residual import ACTResidualConfig

    return ACTResidualConfig(device="cpu", push_to_hub=False)


@dataclass
class TrainSettings:
    """How a policy is trained on a dataset (`training.train_policy`, LeRobot's own trainer)."""

    # Optimizer steps of a training from scratch.
    steps: int = 3000
    # Frames per optimizer step.
    batch_size: int = 32
    view: TrainingViewConfig = field(default_factory=TrainingViewConfig)
    # How the loop trains rounds >= 1 on the aggregate (one of TRAIN_MODES): "finetune" starts round r from round
    # r-1's weights; "retrain" trains from scratch every round; "residual" keeps round 0's policy frozen as the base
    # and trains only a residual head (`residual`) on the correction rounds 1..r (CR-DAgger).
    mode: str = "finetune"
    # Steps of a round >= 1 under "finetune" / "residual"; None = `steps`.
    round_steps: int | None = None
    # The residual head of "residual" rounds: a `<policy.type>_residual` policy config (`lerobot_dagger.policies`);
    # its `base_path` is set by the loop. Its own optimizer / LR presets apply, not `scheduler`.
    residual: PreTrainedConfig = field(default_factory=default_residual)
    # LR schedule instead of the policy's preset (ACT: constant LR), e.g. `type: cosine_decay_with_warmup`
    # (LeRobot's config classes; a schedule longer than the training is scaled to its steps by LeRobot).
    scheduler: LRSchedulerConfig | None = None
    # ACT only: train on action chunks relative to the state each starts from (grippers absolute); the
    # checkpoints' processors convert back (`lerobot_dagger.relative_actions`).
    relative_actions: bool = False
    # DataLoader workers (0 is fastest on 2 cores with the in-memory view).
    num_workers: int = 0
    # Steps between LeRobot's log lines; the progress bar shows every step.
    log_freq: int = 200
    # Steps between intermediate checkpoints; <= 0 saves only the final one.
    save_freq: int = 0

    def validate(self) -> None:
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 1, f"train.{name}", value, "an integer >= 1")
        rs = self.round_steps
        _require(rs is None or (_is_int(rs) and rs >= 1), "train.round_steps", rs, "None or an integer >= 1")
        _require(self.mode in TRAIN_MODES, "train.mode", self.mode, f"one of {list(TRAIN_MODES)}")
        _require(
            _is_int(self.num_workers) and self.num_workers >= 0,
            "train.num_workers",
            self.num_workers,
            "an integer >= 0",
        )
        _require(_is_int(self.log_freq) and self.log_freq >= 1, "train.log_freq", self.log_freq, "an integer >= 1")

    def with_view(self, **changes) -> TrainSettings:
        """A copy whose `view` has `changes` (e.g. `mode="all"`) and keeps its other fields."""
        return replace(self, view=replace(self.view, **changes))

    def steps_for(self, warm_started: bool) -> int:
        """Optimizer steps of a round >= 1 under "finetune" / "residual" (`warm_started`) or from scratch."""
        return self.round_steps if warm_started and self.round_steps is not None else self.steps


@dataclass
class EvalSettings:
    """How a checkpoint is evaluated: the learner alone on held-out seeds, success with a Wilson interval."""

    # Evaluation episodes, one per held-out seed (`evaluate.eval_seeds`).
    episodes: int = 20
    # Parallel env processes.
    num_envs: int = 1
    # Torch device of the policy.
    device: str = "cpu"

    def validate(self) -> None:
        _require(_is_int(self.episodes) and self.episodes >= 1, "eval.episodes", self.episodes, "an integer >= 1")
        _require(_is_int(self.num_envs) and self.num_envs >= 1, "eval.num_envs", self.num_envs, "an integer >= 1")


def default_policy() -> PreTrainedConfig:
    """The small state-observation ACT the CPU presets measured (`configs/transfer_cube_cpu.yaml`).

    ACT's default normalization mapping has no "ENV" entry, so object poses (metres, std ~5 cm) would reach the
    network unnormalized next to unit-variance joints; they are mapped to MEAN_STD here. No CVAE: on scripted
    demonstrations its posterior collapses, and without it a training step takes half the time.
    """
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.act.configuration_act import ACTConfig

    return ACTConfig(
        dim_model=128,
        dim_feedforward=512,
        n_heads=4,
        n_encoder_layers=2,
        n_decoder_layers=1,
        use_vae=False,
        chunk_size=20,
        n_action_steps=10,
        optimizer_lr=1e-3,
        pretrained_backbone_weights=None,
        push_to_hub=False,
        device="cpu",
        normalization_mapping=dict.fromkeys(("VISUAL", "STATE", "ENV", "ACTION"), NormalizationMode.MEAN_STD),
    )
