"""Roll out episodes: env + learner + expert + strategy → frames for the recorder (and for evaluation).

One step of an episode (see `run_episode`)::

    state  = env.get_state()                         # complete simulator snapshot
    label  = expert.act(state)                       # what the expert would do here (always, ~1 ms)
    propose = learner.act(obs)                       # the learner's proposal (skipped for pure demos)
    d      = strategy.decide(propose, label)         # who acts, is it a label, gate score, segment
    exec   = strategy.execute(d, propose, label)     # the expert's action if it acts, else the proposal
    frame  = obs + {action: label if d.labeled else exec, provenance...}   # label: d.label where given (cr_dagger)
    obs    = env.step(exec)

Action chunking on a handover: whenever control passes between learner and expert (either way) the learner's
queued chunk is dropped (`policy.handover()`; the observation history a windowed policy reads is kept), so after
the expert hands back, the learner re-plans from the state the expert left it in instead of replaying actions
planned before the takeover.

Parallelism: `iter_episodes(spec, seeds, num_envs=N)` runs episodes in N worker processes (each builds its own
env, expert and learner once); results come back in seed order, and each episode depends only on its seed, so
the data are identical for any N.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import multiprocessing
import signal
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.config import ExpertSettings, SceneSettings
from lerobot_dagger.envs.aloha.tasks import objects_within_reach
from lerobot_dagger.errors import ConfigError, SimulationUnstableError
from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.doubt import DoubtEstimator
from lerobot_dagger.gating.frames import features_of
from lerobot_dagger.policy_runner import PolicyRunner
from lerobot_dagger.strategies.base import (
    Decision,
    StepSignals,
    Strategy,
    StrategyConfig,
    action_discrepancy,
    make_strategy,
)

logger = logging.getLogger(__name__)

_NAN_ACTION = np.full(schema.ACTION_DIM, np.nan, dtype=np.float32)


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
    #: An object left the arms' reach before success (`tasks.objects_within_reach`: off the table or beyond the
    #: arms): the episode ended there, a failure no one can recover.
    out_of_reach: bool = False
    #: The strategy's own counters of the episode (`Strategy.episode_stats`).
    strategy_stats: dict = field(default_factory=dict)
    #: The simulator state before each frame's action (`SimState`, one per frame) when the strategy queries states
    #: after the rollout (`StrategyConfig.online_expert` False); else empty.
    states: list = field(default_factory=list, repr=False)


def make_frame(obs: dict, features: dict, decision: Decision, label, executed, proposal) -> dict:
    """A recorder frame: the observation's features and the step's provenance (`label` / `proposal` None → NaN)."""
    frame = schema.observation_to_frame(obs, features)
    target = (label if decision.label is None else decision.label) if decision.labeled else executed
    frame[schema.ACTION] = np.asarray(target, dtype=np.float32)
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
    doubt: DoubtEstimator | None = None,
) -> EpisodeResult:
    """Roll out one episode from `env.reset(seed=seed)`.

    The episode ends at truncation (the env's time limit), or `post_success_steps` steps after the first success
    (0: at it), whatever the task state in between, or, before success, at the first state with an object out of
    the arms' reach (`EpisodeResult.out_of_reach`): nothing done from there can succeed, its labels would be the
    expert's futile motion, and a cube falling off the table would stretch the normalization statistics of
    `observation.environment_state` a hundredfold. `EpisodeResult.success` says whether success was reached.

    Args:
        strategy: decides each step; None runs the learner alone (evaluation: no expert queries).
        expert: the expert (needed unless `strategy` is None).
        policy: the learner (needed unless the strategy is pure demonstration).
        features: recorder features; when given, each step's frame is kept in `EpisodeResult.frames`.
        on_frame: optional callback `(frame, step)` (live view), called with each recorded frame.
        post_success_steps: steps to go on after the first success (see `CollectionSettings.post_success_steps`).
        doubt: the learner's doubt estimator, for strategies whose `StepSignals` carry doubt.
    """
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    if strategy is not None:
        strategy.reset(rng)
        expert.reset(seed=int(rng.integers(2**63)))  # the operator's noise depends only on this episode's seed
    if doubt is not None:
        doubt.reset(int(rng.integers(2**63)))
    if policy is not None:
        policy.reset()
    uses_policy = policy is not None and (strategy is None or strategy.config.needs_policy)
    frames, states, stage, t = [], [], 0, 0
    online_expert = strategy is not None and strategy.config.online_expert
    success_step = None  # step count at the first success
    expert_in_control = None
    sim = env.unwrapped
    while True:
        proposal = policy.act(obs) if uses_policy else None
        if strategy is None:
            label, decision = None, _AUTONOMOUS
        else:
            state = sim.get_state()
            label = expert.act(state) if online_expert else None
            if not online_expert:
                states.append(state)
            decision = strategy.decide(proposal, label, _signals(strategy, obs, policy, doubt))
        executed = proposal if strategy is None else strategy.execute(decision, proposal, label)
        if uses_policy and expert_in_control is not None and decision.expert_acts != expert_in_control:
            policy.handover()  # the queued chunk was planned for a different situation
        expert_in_control = decision.expert_acts
        if features is not None:
            frame = make_frame(obs, features, decision, label, executed, proposal)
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
                                 max_reward_stage=stage, unstable=True, strategy_stats=_stats(strategy),
                                 states=states)
        t += 1
        stage = max(stage, int(info["reward_stage"]))
        if success_step is None and info["is_success"]:
            success_step = t
        # The env terminates on success (`_terminated`); past the first success only the post-success budget counts.
        if truncated or (success_step is not None and t - success_step >= post_success_steps):
            break
        if success_step is None and not objects_within_reach(sim.get_state().environment_state):
            return EpisodeResult(seed=seed, success=False, length=t, frames=frames, max_reward_stage=stage,
                                 out_of_reach=True, strategy_stats=_stats(strategy), states=states)
    return EpisodeResult(seed=seed, success=success_step is not None, length=t, frames=frames, max_reward_stage=stage,
                         strategy_stats=_stats(strategy), states=states)


_QUERY_LABEL = Decision(source=schema.ControlSource.EXPERT, labeled=True, segment=schema.Segment.CORRECTION)


def label_from_state(env, expert, state, steps: int, features: dict[str, dict], episode_length: int,
                     release=None, max_steps: int | None = None) -> list[dict]:
    """A state query's labelled segment: restore `state` (a `SimState` saved during a rollout, one the expert can
    recover: `state_queries.recoverable`) and let the expert act for up to `steps` control steps (fewer at the
    episode's time limit `episode_length`, if the physics diverges, or before a state where an object has left the
    arms' reach, `tasks.objects_within_reach`: its motion there labels nothing it could achieve). With `release`
    (called as `release(obs, label)` at every step, True once the learner would agree again: e.g.
    `LearnerAgreement`) the segment goes on past `steps` until it says so, for `max_steps` steps at most.

    Returns recorder frames: the expert in control, every action its label, `segment=CORRECTION`, no learner.
    With the default expert options the first label is exactly the one the expert would have given online.
    """
    sim = env.unwrapped
    obs = sim.set_state(state)
    expert.reset()  # no delay buffer carried over from another state
    frames = []
    for k in range(max(steps, max_steps or 0) if release else steps):
        current = sim.get_state()
        if not objects_within_reach(current.environment_state):
            break
        label = expert.act(current)
        frames.append(make_frame(obs, features, _QUERY_LABEL, label, label, None))
        released = release(obs, label) if release else True
        if state.step + k + 1 >= episode_length or (k + 1 >= steps and released):
            break
        try:
            obs, *_ = sim.step(label)
        except SimulationUnstableError:
            break
    return frames


class LearnerAgreement:
    """When a queried segment may end: once the learner (`runner`, the round's policy) agrees with the expert again,
    its own action at the expert's state (the first of a fresh chunk) within `threshold` of the label (L2,
    `action_discrepancy`) for `window` steps in a row: HG-DAgger's release, for labels given afterwards. A segment
    that stopped earlier, after the expert re-opened a gripper the learner had closed and before it grasped again,
    would teach "open" at closed-gripper states near the object. One per segment: call it at every step."""

    def __init__(self, runner: PolicyRunner, threshold: float, window: int):
        self.runner, self.threshold, self.window = runner, threshold, window
        runner.reset()  # the segment is the runner's episode: its observation window starts here
        self.agreeing = 0

    def __call__(self, obs: dict, label: np.ndarray) -> bool:
        self.runner.observe(obs)
        fresh = self.runner.first_actions(self.runner.window())[0]
        self.agreeing = self.agreeing + 1 if action_discrepancy(fresh, label) < self.threshold else 0
        return self.agreeing >= self.window


def _stats(strategy: Strategy | None) -> dict:
    return {} if strategy is None else strategy.episode_stats()


def _signals(strategy: Strategy, obs: dict, policy: PolicyRunner | None, doubt: DoubtEstimator | None):
    """The step's `StepSignals` for a gated strategy (None for the others)."""
    if not strategy.config.needs_signals:
        return None
    keys = strategy.gate.feature_keys if strategy.gate is not None else []
    features = features_of(schema.observation_to_frame(obs, {k: {} for k in keys}), keys) if keys else None
    frames = policy.window()  # the state `policy.act(obs)` has just seen, with its observation window
    value = float(doubt.doubt(frames)[0]) if doubt is not None else float("nan")
    # Only a hand-back decision reads it: one more forward per step while the expert is in control, none otherwise.
    fresh = policy.first_actions(frames)[0] if getattr(strategy, "expert_in_control", False) else None
    return StepSignals(features=features, doubt=value, fresh_action=fresh)


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a (worker) process needs to roll out episodes of one round."""

    scene: SceneSettings
    strategy: StrategyConfig | None
    round_index: int = 0
    expert: ExpertSettings = ExpertSettings()
    checkpoint: str | None = None
    features: dict | None = None
    device: str = "cpu"
    #: Control steps recorded past the first success (`CollectionSettings.post_success_steps`); evaluation
    #: (no strategy) always stops at the first success.
    post_success_steps: int = 0
    #: The round's gate folder (`gating.bundle`) for gated strategies.
    gate: str | None = None


class _Worker:
    """Env, expert, learner and strategy of one process, built once and reused for its episodes."""

    def __init__(self, spec: RolloutSpec):
        self.spec = spec
        self.env = spec.scene.make_env()
        gate = GateBundle.load(spec.gate, spec.strategy.type) if spec.gate is not None else None
        self.strategy = make_strategy(spec.strategy, spec.round_index, gate) if spec.strategy is not None else None
        self.expert = spec.expert.make(spec.scene.task) if spec.strategy is not None else None
        needs_policy = spec.strategy is None or spec.strategy.needs_policy
        if needs_policy and spec.checkpoint is None:
            raise ConfigError(f"strategy {getattr(spec.strategy, 'type', 'eval')!r} needs a policy checkpoint, got "
                f"None")
        self.policy = PolicyRunner(spec.checkpoint, spec.device) if needs_policy else None
        self.doubt = None
        doubt_settings = spec.strategy.doubt_settings if spec.strategy is not None else None
        if doubt_settings is not None:
            members = [PolicyRunner(m, spec.device) for m in (gate.members if gate is not None else [])]
            self.doubt = DoubtEstimator(doubt_settings, self.policy, members)

    def run(self, seed: int, on_frame=None) -> EpisodeResult:
        post = self.spec.post_success_steps if self.strategy is not None else 0
        return run_episode(
            self.env,
            seed,
            strategy=self.strategy,
            expert=self.expert,
            policy=self.policy,
            features=self.spec.features,
            on_frame=on_frame,
            post_success_steps=post,
            doubt=self.doubt,
        )


_PROCESS_WORKER: _Worker | None = None


def _init_process(spec: RolloutSpec) -> None:
    global _PROCESS_WORKER  # one worker per process; the pool's initializer is the only writer
    import signal

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent alone handles it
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
        raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
    if spec.strategy is not None and not spec.strategy.episodes_independent:
        num_envs = 1  # each episode depends on the earlier ones (online refits): one process, seed order
    if num_envs == 1 or len(seeds) <= 1:
        worker = _Worker(spec)
        for seed in seeds:
            yield worker.run(seed, on_frame=on_frame)
        return
    context = multiprocessing.get_context("spawn")  # torch and MuJoCo GL contexts do not survive fork
    with _sigint_between_episodes() as interrupted:
        pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=min(num_envs, len(seeds)), mp_context=context, initializer=_init_process, initargs=(spec,)
        )
        try:
            for result in pool.map(_run_in_process, seeds):
                if interrupted():
                    break
                yield result
                if interrupted():
                    break
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # running episodes finish, queued ones never start
    if interrupted():
        raise KeyboardInterrupt


@contextlib.contextmanager
def _sigint_between_episodes():
    """While a process pool runs, Ctrl-C sets a flag (checked between episodes) instead of raising at once: a
    `KeyboardInterrupt` raised inside `concurrent.futures`' own locking leaves its shutdown lock held, and the pool's
    cleanup then deadlocks (found by `benchmarks/crash_stress.py`). Yields the flag's reader."""
    hit: list[bool] = []
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is not (
        signal.default_int_handler
    ):
        yield lambda: bool(hit)  # not ours to change (another thread, or Ctrl-C ignored / handled by the caller)
        return
    signal.signal(signal.SIGINT, lambda *_: hit.append(True))
    try:
        yield lambda: bool(hit)
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
