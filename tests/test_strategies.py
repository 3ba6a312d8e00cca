"""Strategies: β schedules, β-mixing draws, the HG-DAgger gate, registry and config validation."""

from __future__ import annotations

from dataclasses import dataclass

import draccus
import numpy as np
import pytest

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.schema import ControlSource, Segment
from lerobot_dagger.strategies import (
    BCConfig,
    CRDAggerConfig,
    DAggerConfig,
    HGDAggerConfig,
    StrategyConfig,
    make_strategy,
)


def test_beta_schedules():
    assert [DAggerConfig(beta=0.7).beta_at(r) for r in (1, 2, 5)] == [0.7, 0.7, 0.7]
    lin = DAggerConfig(beta=0.8, schedule="linear", slope=0.3, beta_min=0.1)
    assert [round(lin.beta_at(r), 6) for r in (1, 2, 3, 4)] == [0.8, 0.5, 0.2, 0.1]
    exp = DAggerConfig(beta=0.8, schedule="exponential", decay=0.5)
    assert [exp.beta_at(r) for r in (1, 2, 3)] == [0.8, 0.4, 0.2]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"beta": 1.5}, r"beta must be in \[0, 1\], got 1.5"),
        ({"beta": -0.1}, "beta must be in"),
        ({"schedule": "cosine"}, "schedule must be one of"),
        ({"schedule": "exponential", "decay": 0.0}, r"decay must be in \(0, 1\]"),
        ({"beta": 0.3, "beta_min": 0.5}, "beta_min must be in"),
        ({"block": 0}, "block must be an integer >= 1, got 0"),
        ({"block": 2.5}, "block must be an integer >= 1, got 2.5"),
    ],
)
def test_dagger_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        make_strategy(DAggerConfig(**kwargs), 1)


def test_beta_mixing_fraction_and_labels():
    strategy = make_strategy(DAggerConfig(beta=0.3), 1)
    strategy.reset(np.random.default_rng(0))
    decisions = [strategy.decide(np.zeros(14), np.ones(14)) for _ in range(4000)]
    expert = np.mean([d.source == ControlSource.BETA_EXPERT for d in decisions])
    assert abs(expert - 0.3) < 0.03
    assert all(d.labeled and not d.intervention for d in decisions)
    again = make_strategy(DAggerConfig(beta=0.3), 1)
    again.reset(np.random.default_rng(0))
    assert [again.decide(None, np.ones(14)).source for _ in range(4000)] == [d.source for d in decisions]


def test_beta_mixing_in_blocks_flips_once_per_block():
    strategy = make_strategy(DAggerConfig(beta=0.5, block=10), 1)
    strategy.reset(np.random.default_rng(0))
    sources = np.array([strategy.decide(np.zeros(14), np.ones(14)).source for _ in range(4000)]).reshape(400, 10)
    assert np.all(sources == sources[:, :1])  # one source per block of 10 steps
    assert abs(np.mean(sources[:, 0] == ControlSource.BETA_EXPERT) - 0.5) < 0.08
    strategy.reset(np.random.default_rng(0))  # a new episode starts a new block
    assert strategy.decide(None, np.ones(14)).source == sources[0, 0]


def test_bc_is_pure_demonstration():
    strategy = make_strategy(BCConfig(), 0)
    strategy.reset(np.random.default_rng(0))
    d = strategy.decide(None, np.zeros(14))
    assert d.source == ControlSource.EXPERT and d.labeled and not d.intervention
    assert not BCConfig().needs_policy and DAggerConfig().needs_policy


def test_bc_dart_noise_moves_the_arms_and_keeps_clean_labels():
    from lerobot_dagger.schema import ARM_JOINT_DIMS

    assert ARM_JOINT_DIMS == [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
    label = np.linspace(-1, 1, 14).astype(np.float32)
    plain = make_strategy(BCConfig(), 0)
    plain.reset(np.random.default_rng(0))
    assert plain.execute(plain.decide(None, label), None, label) is label

    def offsets(seed, n=4000, **kw):
        strategy = make_strategy(BCConfig(execution_noise_std=0.02, **kw), 0)
        strategy.reset(np.random.default_rng(seed))
        out = []
        for _ in range(n):
            decision = strategy.decide(None, label)
            assert decision.labeled and decision.expert_acts  # the recorded label is the clean expert action
            executed = strategy.execute(decision, None, label)
            assert executed.dtype == label.dtype and executed.shape == (14,)
            out.append(executed.astype(np.float64) - label)
        return np.array(out)

    d = offsets(0)
    assert np.all(d[:, [6, 13]] == 0)  # grippers untouched
    arm = d[:, ARM_JOINT_DIMS]
    assert 0.017 < arm.std() < 0.023  # the stationary std
    lag1 = np.mean([np.corrcoef(arm[1:, j], arm[:-1, j])[0, 1] for j in range(12)])
    assert 0.85 < lag1 < 0.95  # AR(1) with corr 0.9
    white = offsets(0, execution_noise_corr=0.0)[:, ARM_JOINT_DIMS]
    assert abs(np.mean([np.corrcoef(white[1:, j], white[:-1, j])[0, 1] for j in range(12)])) < 0.05
    assert np.array_equal(offsets(3, n=50), offsets(3, n=50)) and not np.array_equal(offsets(3, n=50), offsets(4, n=50))


@pytest.mark.parametrize(
    "kwargs, match",
    [({"execution_noise_std": -0.1}, "-0.1"), ({"execution_noise_std": float("inf")}, "inf"),
     ({"execution_noise_corr": 1.0}, "1.0"), ({"execution_noise_corr": -0.5}, "-0.5")],
)
def test_bc_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        make_strategy(BCConfig(**kwargs), 0)


def test_hg_dagger_gate_takes_over_and_hands_back():
    cfg = HGDAggerConfig(threshold=0.5, window=3, release_threshold=0.2, release_window=2, min_takeover_steps=4)
    strategy = make_strategy(cfg, 1)
    strategy.reset(np.random.default_rng(0))
    expert = np.zeros(14)
    far, near = np.full(14, 0.5), np.zeros(14)  # distance sqrt(14)*0.5 ≈ 1.87 vs 0
    seq = [far, far, near, far, far, far, far, near, near, near, near, near, near, near]
    out = [strategy.decide(p, expert) for p in seq]
    control = [d.source == ControlSource.EXPERT for d in out]
    # 2 far then a near resets the window; 3 far in a row → takeover at step 5; the expert keeps control for
    # min_takeover_steps=4 steps (5-8) and hands back at step 9, after 2+ near steps in a row.
    assert control == [False, False, False, False, False, True, True, True, True, False, False, False, False, False]
    for d, c in zip(out, control, strict=True):
        assert d.labeled == c and d.intervention == c
        assert d.segment == (Segment.RECOVERY if c else Segment.NONE)
    assert out[0].gate_score == pytest.approx(np.sqrt(14) * 0.5)


def test_hg_dagger_stall_rule_takes_over_a_persistent_small_disagreement():
    # A stalled learner: one expert step (L2 0.075) from the label, under threshold=0.3 on every step.
    stall, agree = np.full(14, 0.02), np.zeros(14)
    expert = np.zeros(14)
    seq = [stall] * 4 + [agree] + [stall] * 6 + [agree] * 12
    plain = make_strategy(HGDAggerConfig(threshold=0.3, window=3), 1)
    plain.reset(np.random.default_rng(0))
    assert not any(plain.decide(p, expert).expert_acts for p in seq)
    assert plain.episode_stats() == {}
    assert "stall_threshold" not in plain.episode_params() and "threshold" in plain.episode_params()
    cfg = HGDAggerConfig(threshold=0.3, window=3, release_threshold=0.05, release_window=2, min_takeover_steps=3,
                         stall_window=5, stall_threshold=0.05)
    strategy = make_strategy(cfg, 1)
    strategy.reset(np.random.default_rng(0))
    control = [strategy.decide(p, expert).expert_acts for p in seq]
    # 4 stalled steps then an agreeing one restart the count; 5 in a row (steps 5-9) → takeover at step 9; the
    # expert keeps control for min_takeover_steps=3 steps (9-11) and hands back at step 12, the second agreeing one.
    assert [i for i, c in enumerate(control) if c] == [9, 10, 11]
    assert strategy.episode_stats() == {"stall_takeovers": 1}
    assert strategy.episode_params()["stall_threshold"] == 0.05
    strategy.reset(np.random.default_rng(0))
    assert strategy.episode_stats() == {"stall_takeovers": 0}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": 0.0}, "threshold must be > 0"),
        ({"threshold": 0.2, "release_threshold": 0.3}, "release_threshold must be in"),
        ({"window": 0}, "window must be >= 1"),
        ({"stall_window": -1}, r"stall_window must be an integer >= 0 \(0: off\), got -1"),
        ({"stall_window": 50, "stall_threshold": 0.3}, r"stall_threshold must be in \(0, threshold=0.3\), got 0.3"),
    ],
)
def test_hg_dagger_config_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        make_strategy(HGDAggerConfig(**kwargs), 1)


def test_cr_dagger_pushes_the_learner_within_the_bound_and_keeps_it_in_control():
    """While the gate is engaged the executed action and the label are the proposal plus the expert's delta clipped
    per dimension (joints and grippers bounded apart); the learner stays in control (no handover)."""
    from lerobot_dagger.schema import ARM_JOINT_DIMS, GRIPPER_DIMS

    cfg = CRDAggerConfig(threshold=0.1, window=2, release_threshold=0.05, release_window=2, max_joint_push=0.05,
                         max_gripper_push=0.2)
    strategy = make_strategy(cfg, 1)
    strategy.reset(np.random.default_rng(0))
    proposal = np.zeros(14, dtype=np.float32)
    expert = np.full(14, 0.02)
    expert[0], expert[GRIPPER_DIMS[0]], expert[GRIPPER_DIMS[1]] = -0.3, 0.9, 0.1  # beyond / within the bounds
    out = [strategy.decide(proposal, expert) for _ in range(3)]
    assert [d.source for d in out] == [ControlSource.POLICY, ControlSource.CORRECTED, ControlSource.CORRECTED]
    assert not any(d.expert_acts for d in out) and not out[0].labeled and out[0].label is None
    d = out[1]
    assert d.labeled and d.intervention and d.segment == Segment.CORRECTION
    want = np.full(14, 0.02)
    want[0], want[GRIPPER_DIMS[0]], want[GRIPPER_DIMS[1]] = -0.05, 0.2, 0.1
    np.testing.assert_allclose(d.label, want, rtol=1e-6)
    assert d.label.dtype == proposal.dtype
    np.testing.assert_array_equal(strategy.execute(d, proposal, expert), d.label)
    assert np.all(np.abs(d.label - proposal)[ARM_JOINT_DIMS] <= 0.05 + 1e-7)
    near = [strategy.decide(expert, expert) for _ in range(2)]  # the learner agrees: released after 2 steps
    assert [n.source for n in near] == [ControlSource.CORRECTED, ControlSource.POLICY]
    assert strategy.episode_stats() == {"pushes": 3, "clipped_pushes": 2}


@pytest.mark.parametrize("field", ["max_joint_push", "max_gripper_push"])
@pytest.mark.parametrize("value", [0.0, -0.1, float("nan")])
def test_cr_dagger_refuses_a_push_bound_that_is_not_positive(field, value):
    with pytest.raises(ConfigError, match=f"strategy.{field} must be > 0, got {value}"):
        make_strategy(CRDAggerConfig(**{field: value}), 1)


def test_registry_and_cli_selection():
    assert {"bc", "dagger", "hg_dagger"} <= set(StrategyConfig.get_known_choices())

    @dataclass
    class Holder:
        strategy: StrategyConfig

    parsed = draccus.parse(Holder, args=["--strategy.type=dagger", "--strategy.beta=0.2", "--strategy.schedule=linear"])
    assert isinstance(parsed.strategy, DAggerConfig) and parsed.strategy.beta == 0.2
    assert parsed.strategy.params()["type"] == "dagger"
    with pytest.raises(SystemExit):  # draccus lists the known choices for an unknown name
        draccus.parse(Holder, args=["--strategy.type=dagr"])


def test_dart_demo_episode_records_clean_labels_and_noisy_execution():
    """Through the real collection loop: `action` = `expert_action` (clean), `executed_action` = it + the noise."""
    from lerobot_dagger.config import ExpertSettings, SceneSettings
    from lerobot_dagger.rollout import run_episode
    from lerobot_dagger.schema import ARM_JOINT_DIMS

    scene = SceneSettings(episode_length=30)
    env, expert = scene.make_env(), ExpertSettings().make("transfer_cube")
    strategy = make_strategy(BCConfig(execution_noise_std=0.02), 0)
    frames = run_episode(env, 5, strategy=strategy, expert=expert, features=scene.features(False)).frames
    again = run_episode(env, 5, strategy=strategy, expert=expert, features=scene.features(False)).frames
    env.close()
    assert len(frames) == 30
    action = np.stack([f["action"] for f in frames])
    assert np.array_equal(action, np.stack([f["expert_action"] for f in frames]))
    offset = np.stack([f["executed_action"] for f in frames]).astype(np.float64) - action
    assert np.all(offset[:, [6, 13]] == 0) and 0.01 < offset[:, ARM_JOINT_DIMS].std() < 0.03
    assert np.array_equal(action, np.stack([f["action"] for f in again]))  # same seed, same episode


def test_a_strategy_spec_keeps_the_presets_own_config_or_gives_the_types_defaults_with_its_options():
    from lerobot_dagger.strategies import strategy_from_spec

    preset = HGDAggerConfig(threshold=0.3, window=3)
    assert strategy_from_spec("hg_dagger", preset) is preset
    assert strategy_from_spec("hg_dagger:window=5", preset) == HGDAggerConfig(window=5)
    assert strategy_from_spec("dagger:beta=0.25,block=10", preset) == DAggerConfig(beta=0.25, block=10)
    with pytest.raises(ConfigError, match="Unknown strategy 'hgdagger' in 'hgdagger:window=5'; expected one of"):
        strategy_from_spec("hgdagger:window=5")
