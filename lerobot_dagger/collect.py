"""Roll out episodes: env + learner + expert + strategy → frames for the recorder (and for evaluation).

One step of an episode (see `run_episode`)::

    state  = env.get_state()                         # complete simulator snapshot
    label  = expert.act(state)                       # what the expert would do here (always, ~1 ms)
    propose = learner.act(obs)                       # the learner's proposal (skipped for pure demos)
    d      = strategy.decide(propose, label)         # who acts, is it a label, gate score, segment
    exec   = label if d.expert_acts else propose
    frame  = obs + {action: label if d.labeled else exec, provenance...}
    obs    = env.step(exec)

Action chunking on a handover: whenever control passes between learner and expert (either way) the learner's
queued chunk is dropped (`policy.reset()`), so after the expert hands back, the learner re-plans from the state
the expert left it in instead of replaying actions planned before the takeover.

Parallelism: `iter_episodes(spec, seeds, num_envs=N)` runs episodes in N worker processes (each builds its own
env, expert and learner once); results come back in seed order, and each episode depends only on its seed, so
the data are identical for any N.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import multiprocessing
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.errors import SimulationUnstableError
from lerobot_dagger.relative_actions import has_relative_steps
from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, make_strategy

logger = logging.getLogger(__name__)

_NAN_ACTION = np.full(schema.ACTION_DIM, np.nan, dtype=np.float32)


@dataclass
class SceneConfig:
    """Which scene and observations. Base of the command configs (`--task=insertion --obs_type=state ...`) and,
    being plain data, what worker processes receive to rebuild the env."""

    task: str = "transfer_cube"
    # "state" | "pixels_agent_pos" (images of `cameras`)
    obs_type: str = "state"
    cameras: list[str] = field(default_factory=lambda: ["top"])
    observation_height: int = 480
    observation_width: int = 640
    # control steps per episode (50 Hz)
    episode_length: int = 400
    # Collection only: control steps recorded after the first success (the env terminates there). Without them a
    # demo ends at the first touch of the handover, so the closing of the receiving gripper is labelled on a
    # frame or two and a learner never learns to close it; gym-aloha's scripted demos run the full episode.
    # Evaluation always stops at the first success. Never past episode_length.
    post_success_steps: int = 50

    @property
    def scene(self) -> SceneConfig:
        """Just the scene fields (a small picklable copy for worker processes)."""
        return SceneConfig(**{f.name: getattr(self, f.name) for f in fields(SceneConfig)})

    def validate_scene(self) -> None:
        from lerobot_dagger.envs import GYM_IDS
        from lerobot_dagger.envs.aloha.scene import CAMERAS
        from lerobot_dagger.errors import ConfigError

        if self.task not in GYM_IDS:
            raise ConfigError(f"Unknown task {self.task!r}; expected one of {sorted(GYM_IDS)}")
        if self.obs_type not in ("state", "pixels_agent_pos"):
            raise ConfigError(f"obs_type must be 'state' or 'pixels_agent_pos', got {self.obs_type!r}")
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise ConfigError(f"Unknown camera(s) {unknown}; expected a subset of {list(CAMERAS)}")
        if self.episode_length < 1:
            raise ConfigError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.post_success_steps < 0:
            raise ConfigError(f"post_success_steps must be >= 0, got {self.post_success_steps}")

    def make_env(self):
        from lerobot_dagger.envs import make_env

        options = {}
        if self.obs_type != "state":
            options = dict(cameras=tuple(self.cameras), observation_height=self.observation_height,
                           observation_width=self.observation_width)
        return make_env(self.task, obs_type=self.obs_type, max_episode_steps=self.episode_length, **options)

    def features(self, use_videos: bool = True) -> dict[str, dict]:
        """Recorder features: the observations of this scene plus the DAgger columns."""
        from lerobot_dagger.envs.aloha.tasks import get_task

        if self.obs_type == "state":
            return schema.observation_features(get_task(self.task).env_state_dim) | schema.dagger_features()
        cams = {c: (self.observation_height, self.observation_width) for c in self.cameras}
        return schema.observation_features(None, cams, use_videos=use_videos) | schema.dagger_features()


@dataclass(frozen=True)
class ExpertSpec:
    """Options of the simulated operator (see `lerobot_dagger.envs.aloha.experts.Expert`)."""

    noise_std: float = 0.0
    delay_steps: int = 0
    skill: float = 1.0
    # Labels that push friction-stalled shoulder / elbow joints a full dead band (off: gym-aloha-like small steps).
    break_friction: bool = False

    def make(self, task: str):
        from lerobot_dagger.envs.aloha.experts import make_expert

        return make_expert(task, noise_std=self.noise_std, delay_steps=self.delay_steps, skill=self.skill, seed=0,
                           break_friction=self.break_friction)


class PolicyRunner:
    """A LeRobot policy checkpoint with its processors, acting on single env observations.

    Args:
        checkpoint: a `pretrained_model/` folder written by LeRobot's trainer.
        device: torch device for inference.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        from lerobot_dagger.errors import CheckpointNotFoundError

        path = Path(checkpoint)
        if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
            raise CheckpointNotFoundError(f"No pretrained policy at {path} (expected config.json and model.safetensors)")
        self.path = path
        self._torch = torch
        config = PreTrainedConfig.from_pretrained(path)
        config.device = device
        config.pretrained_path = path
        self.policy = get_policy_class(config.type).from_pretrained(path, config=config)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
        )
        self.input_keys = tuple(config.input_features)
        self.device = device
        # A checkpoint trained on relative action chunks (lerobot_dagger.relative_actions) must anchor every chunk
        # at the state it was predicted from; the per-step select_action path would re-anchor queued actions.
        self.relative_chunks = has_relative_steps(self.preprocessor, self.postprocessor)
        self._queue: collections.deque = collections.deque()

    def reset(self) -> None:
        """Drop queued actions (new episode or handover)."""
        self.policy.reset()
        self._queue.clear()

    def act(self, obs: dict) -> np.ndarray:
        """(14,) float32 action for one env observation (gym-aloha keys)."""
        torch = self._torch
        batch = {}
        frame = schema.observation_to_frame(obs, {k: {} for k in self.input_keys})
        for key, value in frame.items():
            tensor = torch.from_numpy(value)
            if value.dtype == np.uint8:  # (H, W, 3) uint8 → (3, H, W) float in [0, 1], as LeRobot's env path
                tensor = tensor.permute(2, 0, 1).float() / 255.0
            batch[key] = tensor.unsqueeze(0)
        with torch.inference_mode():
            if not self.relative_chunks:
                action = self.postprocessor(self.policy.select_action(self.preprocessor(batch)))
                return action.squeeze(0).cpu().numpy().astype(np.float32)
            if not self._queue:  # as ACT's select_action, but the chunk is postprocessed whole, at its first state
                chunk = self.policy.predict_action_chunk(self.preprocessor(batch))[:, : self.policy.config.n_action_steps]
                self._queue.extend(self.postprocessor(chunk).squeeze(0).cpu().numpy().astype(np.float32))
            return self._queue.popleft()


@dataclass
class EpisodeResult:
    """One rolled-out episode. `frames` are recorder frames (empty when not recording)."""

    seed: int
    success: bool
    length: int
    frames: list[dict] = field(default_factory=list, repr=False)
    max_reward_stage: int = 0
    #: The simulation diverged (e.g. a learner commanded violent jumps): the episode ended at that step (a failure
    #: unless it had already succeeded, during post-success steps).
    unstable: bool = False


def _frame(obs: dict, features: dict, decision: Decision, label, executed, proposal) -> dict:
    frame = schema.observation_to_frame(obs, features)
    frame[schema.ACTION] = np.asarray(label if decision.labeled else executed, dtype=np.float32)
    frame[schema.INTERVENTION] = np.array([decision.intervention])
    frame[schema.CONTROL_SOURCE] = np.array([int(decision.source)], dtype=np.int64)
    frame[schema.EXPERT_LABELED] = np.array([decision.labeled])
    frame[schema.POLICY_ACTION] = _NAN_ACTION if proposal is None else np.asarray(proposal, dtype=np.float32)
    frame[schema.EXPERT_ACTION] = _NAN_ACTION if label is None else np.asarray(label, dtype=np.float32)
    frame[schema.EXECUTED_ACTION] = np.asarray(executed, dtype=np.float32)
    frame[schema.GATE_SCORE] = np.array([decision.gate_score], dtype=np.float32)
    frame[schema.SEGMENT] = np.array([int(decision.segment)], dtype=np.int64)
    return frame


_AUTONOMOUS = Decision(source=schema.ControlSource.POLICY, labeled=False)


def run_episode(
    env,
    seed: int,
    *,
    strategy: Strategy | None,
    expert=None,
    policy: PolicyRunner | None = None,
    features: dict[str, dict] | None = None,
    on_frame=None,
    post_success_steps: int = 0,
) -> EpisodeResult:
    """Roll out one episode from `env.reset(seed=seed)`.

    The episode ends at truncation (the env's time limit), or `post_success_steps` steps after the first success
    (0: at it), whatever the task state in between; `EpisodeResult.success` says whether success was reached.

    Args:
        strategy: decides each step; None runs the learner alone (evaluation: no expert queries).
        expert: the expert (needed unless `strategy` is None).
        policy: the learner (needed unless the strategy is pure demonstration).
        features: recorder features; when given, each step's frame is kept in `EpisodeResult.frames`.
        on_frame: optional callback `(frame, step)` (live view), called with each recorded frame.
        post_success_steps: steps to go on after the first success (see `SceneConfig.post_success_steps`).
    """
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    if strategy is not None:
        strategy.reset(rng)
        expert.reset(seed=int(rng.integers(2**63)))  # the operator's noise depends only on this episode's seed
    if policy is not None:
        policy.reset()
    uses_policy = policy is not None and (strategy is None or strategy.config.needs_policy)
    frames, stage, t = [], 0, 0
    success_step = None  # step count at the first success
    expert_in_control = None
    sim = env.unwrapped
    while True:
        proposal = policy.act(obs) if uses_policy else None
        if strategy is None:
            label, decision = None, _AUTONOMOUS
        else:
            label = expert.act(sim.get_state())
            decision = strategy.decide(proposal, label)
        executed = proposal if strategy is None else strategy.execute(decision, proposal, label)
        if uses_policy and expert_in_control is not None and decision.expert_acts != expert_in_control:
            policy.reset()  # handover: the queued chunk was planned for a different situation
        expert_in_control = decision.expert_acts
        if features is not None:
            frame = _frame(obs, features, decision, label, executed, proposal)
            frames.append(frame)
            if on_frame is not None:
                on_frame(frame, t)
        try:
            obs, _, _terminated, truncated, info = env.step(executed)
        except SimulationUnstableError as err:
            # Keep the frames up to and including the step that broke the physics (its observation and label are
            # valid); the episode ends there, not the round (a success reached before the post-success steps stays).
            logger.warning("episode seed %d ended early: %s", seed, err)
            return EpisodeResult(seed=seed, success=success_step is not None, length=t + 1, frames=frames,
                                 max_reward_stage=stage, unstable=True)
        t += 1
        stage = max(stage, int(info["reward_stage"]))
        if success_step is None and info["is_success"]:
            success_step = t
        # The env terminates on success (`_terminated`); past the first success only the post-success budget counts.
        if truncated or (success_step is not None and t - success_step >= post_success_steps):
            break
    return EpisodeResult(seed=seed, success=success_step is not None, length=t, frames=frames, max_reward_stage=stage)


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a (worker) process needs to roll out episodes of one round."""

    scene: SceneConfig
    strategy: StrategyConfig | None
    round_index: int = 0
    expert: ExpertSpec = ExpertSpec()
    checkpoint: str | None = None
    features: dict | None = None
    device: str = "cpu"


class _Worker:
    """Env, expert, learner and strategy of one process, built once and reused for its episodes."""

    def __init__(self, spec: RolloutSpec):
        self.spec = spec
        self.env = spec.scene.make_env()
        self.strategy = make_strategy(spec.strategy, spec.round_index) if spec.strategy is not None else None
        self.expert = spec.expert.make(spec.scene.task) if spec.strategy is not None else None
        needs_policy = spec.strategy is None or spec.strategy.needs_policy
        if needs_policy and spec.checkpoint is None:
            from lerobot_dagger.errors import ConfigError

            raise ConfigError(f"strategy {getattr(spec.strategy, 'type', 'eval')!r} needs a policy checkpoint, got None")
        self.policy = PolicyRunner(spec.checkpoint, spec.device) if needs_policy else None

    def run(self, seed: int, on_frame=None) -> EpisodeResult:
        # Collection goes on past the first success; evaluation (no strategy) stops there.
        post = self.spec.scene.post_success_steps if self.strategy is not None else 0
        return run_episode(
            self.env, seed, strategy=self.strategy, expert=self.expert, policy=self.policy, features=self.spec.features,
            on_frame=on_frame, post_success_steps=post,
        )


_PROCESS_WORKER: _Worker | None = None


def _init_process(spec: RolloutSpec) -> None:
    global _PROCESS_WORKER  # one worker per process; the pool's initializer is the only writer
    import torch

    torch.set_num_threads(1)  # N processes on N cores: no oversubscription
    _PROCESS_WORKER = _Worker(spec)


def _run_in_process(seed: int) -> EpisodeResult:
    return _PROCESS_WORKER.run(seed)


def iter_episodes(spec: RolloutSpec, seeds: Sequence[int], num_envs: int = 1, on_frame=None) -> Iterator[EpisodeResult]:
    """Yield the episodes of `seeds` in order, rolled out in `num_envs` processes (1: in this process).

    `on_frame` (live view) is only supported in-process (num_envs=1).
    """
    seeds = [int(s) for s in seeds]
    if num_envs < 1:
        from lerobot_dagger.errors import ConfigError

        raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
    if num_envs == 1 or len(seeds) <= 1:
        worker = _Worker(spec)
        for seed in seeds:
            yield worker.run(seed, on_frame=on_frame)
        return
    context = multiprocessing.get_context("spawn")  # torch and MuJoCo GL contexts do not survive fork
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=min(num_envs, len(seeds)), mp_context=context, initializer=_init_process, initargs=(spec,)
    ) as pool:
        yield from pool.map(_run_in_process, seeds)
