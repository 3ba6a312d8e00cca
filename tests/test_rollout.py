"""The rollout engine on real physics: one episode step by step, handovers, parallel workers, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures import STATE_FEATURES, CubePushedOffTable, tiny_run_config

from lerobot_dagger import schema
from lerobot_dagger.config import CollectionSettings, ExpertSettings, SceneSettings
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.loop import read_progress, run
from lerobot_dagger.rollout import RolloutSpec, iter_episodes, run_episode
from lerobot_dagger.schema import ControlSource
from lerobot_dagger.strategies import DAggerConfig, Decision, HGDAggerConfig, Strategy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    """A tiny ACT trained on 2 transfer-cube demos (round 0 of the loop)."""
    out = run(tiny_run_config(tmp_path_factory.mktemp("rollout") / "run", rounds=0))
    return read_progress(out)["checkpoints"]["0"]


def test_handover_drops_the_learner_queue(checkpoint):
    """With chunking, a handover drops the queued chunk: the learner re-plans right after every switch (and the
    episode is reset once, at its start)."""
    from lerobot_dagger.policy_runner import PolicyRunner

    ckpt = checkpoint
    runner = PolicyRunner(ckpt)
    calls = []
    reset, handover = runner.reset, runner.handover
    runner.reset = lambda: (calls.append("reset"), reset())[1]
    runner.handover = lambda: (calls.append("handover"), handover())[1]
    scene = SceneSettings(episode_length=30)
    env = scene.make_env()

    class Alternating(Strategy):  # hands control back and forth every 4 steps
        def reset(self, rng):
            self.t = 0

        def decide(self, policy_action, expert_action, signals=None):
            self.t += 1
            expert = (self.t - 1) // 4 % 2 == 1
            return Decision(
                ControlSource.EXPERT if expert else ControlSource.POLICY, labeled=expert, intervention=expert
            )

    strategy = Alternating(HGDAggerConfig(), 1)
    result = run_episode(
        env, 3, strategy=strategy, expert=ExpertSettings().make("transfer_cube"), policy=runner, features=STATE_FEATURES
    )
    sources = [bool(f[schema.INTERVENTION][0]) for f in result.frames]
    switches = sum(a != b for a, b in zip(sources, sources[1:]))
    assert switches == 7
    assert calls == ["reset"] + ["handover"] * switches


def test_parallel_collection_gives_identical_episodes(checkpoint):
    ckpt = checkpoint
    features = STATE_FEATURES
    spec = RolloutSpec(
        scene=SceneSettings(episode_length=15),
        strategy=DAggerConfig(beta=0.5),
        round_index=1,
        checkpoint=ckpt,
        features=features,
    )
    seeds = [11, 12, 13]
    serial = list(iter_episodes(spec, seeds, num_envs=1))
    parallel = list(iter_episodes(spec, seeds, num_envs=2))
    assert [r.seed for r in parallel] == seeds
    for a, b in zip(serial, parallel, strict=True):
        assert a.length == b.length
        for fa, fb in zip(a.frames, b.frames, strict=True):
            for key in fa:
                np.testing.assert_array_equal(fa[key], fb[key])


def test_hg_dagger_labels_only_under_expert_control(checkpoint):
    from lerobot_dagger.policy_runner import PolicyRunner
    from lerobot_dagger.strategies import make_strategy

    ckpt = checkpoint
    strategy = make_strategy(
        HGDAggerConfig(threshold=0.02, window=2, release_threshold=0.02, release_window=1, min_takeover_steps=3), 1
    )
    result = run_episode(
        SceneSettings(episode_length=40).make_env(),
        5,
        strategy=strategy,
        expert=ExpertSettings().make("transfer_cube"),
        policy=PolicyRunner(ckpt),
        features=STATE_FEATURES,
    )
    flags = np.array([f[schema.INTERVENTION][0] for f in result.frames])
    assert flags.any() and not flags[0]  # the gate needs `window`=2 steps above threshold first
    for f, expert_in_control in zip(result.frames, flags, strict=True):
        assert f[schema.EXPERT_LABELED][0] == expert_in_control
        np.testing.assert_array_equal(
            f[schema.EXECUTED_ACTION], f[schema.EXPERT_ACTION] if expert_in_control else f[schema.POLICY_ACTION]
        )
        np.testing.assert_array_equal(f[schema.ACTION], f[schema.EXECUTED_ACTION])
        assert np.isfinite(f[schema.GATE_SCORE][0])


def test_same_seed_same_episode_with_a_noisy_operator():
    from lerobot_dagger.strategies import BCConfig, make_strategy

    features = STATE_FEATURES
    scene = SceneSettings(episode_length=25)
    expert = ExpertSettings(noise_std=0.05).make("transfer_cube")

    def episode(seed):
        return run_episode(
            scene.make_env(), seed, strategy=make_strategy(BCConfig(), 0), expert=expert, features=features
        )

    a, b, c = episode(4), episode(4), episode(5)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa[schema.EXECUTED_ACTION], fb[schema.EXECUTED_ACTION])
    assert not np.allclose(a.frames[3][schema.EXECUTED_ACTION], c.frames[3][schema.EXECUTED_ACTION])


def test_unstable_simulation_ends_the_episode_not_the_run(tmp_path, monkeypatch):
    """A learner that commands violent jumps diverges MuJoCo: the episode ends early as a failure, frames kept."""
    from lerobot_dagger.strategies import BCConfig, make_strategy

    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory on warnings

    class Violent:  # a "policy" slamming joint targets across their whole range every step
        def __init__(self, env):
            self.rng, self.space = np.random.default_rng(0), env.unwrapped.action_space

        def reset(self):
            pass

        def act(self, obs):
            return self.rng.uniform(self.space.low, self.space.high).astype(np.float32)

    env = SceneSettings(task="insertion", episode_length=200).make_env()
    result = run_episode(
        env, 0, strategy=None, policy=Violent(env), features=schema.observation_features(14) | schema.dagger_features()
    )
    assert result.unstable and not result.success
    assert 0 < result.length < 200 and len(result.frames) == result.length
    assert make_strategy(BCConfig(), 0)  # the module stays usable afterwards


def test_an_object_leaving_reach_ends_the_episode_before_any_frame_there():
    """The cube sent sliding off the table's edge (a real push: its velocity set after reset) while the arms hold
    their start pose: the episode ends at the first state with the cube out of reach, as a failure, and none of its
    frames has the cube there (a cube falling off the table would stretch the normalization statistics)."""
    from lerobot_dagger.envs.aloha.robot import START_ARM_POSE
    from lerobot_dagger.envs.aloha.tasks import objects_within_reach

    class Still:  # holds the start pose
        def reset(self):
            pass

        def act(self, obs):
            return np.r_[START_ARM_POSE[:6], 1.0, START_ARM_POSE[8:14], 1.0].astype(np.float32)

    env = CubePushedOffTable(SceneSettings(episode_length=400).make_env())
    result = run_episode(env, 0, strategy=None, policy=Still(), features=STATE_FEATURES)
    assert result.out_of_reach and not result.success and not result.unstable
    assert 0 < result.length < 50 and len(result.frames) == result.length
    assert all(objects_within_reach(f[schema.OBS_ENV_STATE]) for f in result.frames)
    assert not objects_within_reach(env.unwrapped.get_state().environment_state)
    undisturbed = run_episode(SceneSettings(episode_length=60).make_env(), 0, strategy=None, policy=Still())
    assert not undisturbed.out_of_reach and undisturbed.length == 60


def test_collection_goes_on_after_success():
    """Demos record `post_success_steps` past the first success (the handover's closing grip gets labels);
    the same episode without that budget ends at the success step; never past episode_length. (Evaluation, which
    runs no strategy, passes no budget: see `_Worker.run`.)"""
    from lerobot_dagger.strategies import BCConfig, make_strategy

    features = STATE_FEATURES
    expert = ExpertSettings().make("transfer_cube")

    def demo(post, episode_length=400):
        env = SceneSettings(episode_length=episode_length).make_env()
        return run_episode(
            env, 0, strategy=make_strategy(BCConfig(), 0), expert=expert, features=features, post_success_steps=post
        )

    at_success, after = demo(0), demo(7)
    assert at_success.success and after.success
    assert after.length == at_success.length + 7 == len(after.frames)
    for a, b in zip(at_success.frames, after.frames, strict=False):  # the same episode up to the success
        np.testing.assert_array_equal(a[schema.ACTION], b[schema.ACTION])
    # The frames after the success are expert labels with the receiving (left) gripper closed on the cube.
    assert all(f[schema.EXPERT_LABELED][0] for f in after.frames)
    assert all(f[schema.ACTION][6] < 0.5 for f in after.frames[at_success.length :])
    clipped = demo(1000, episode_length=at_success.length + 3)
    assert clipped.success and clipped.length == at_success.length + 3
    # Through the collection worker: it uses the collection's budget.
    spec = RolloutSpec(scene=SceneSettings(), strategy=BCConfig(), features=features, post_success_steps=5)
    (collected,) = iter_episodes(spec, [0])
    assert collected.length == at_success.length + 5
    with pytest.raises(ConfigError, match="post_success_steps"):
        CollectionSettings(post_success_steps=-1).validate()
