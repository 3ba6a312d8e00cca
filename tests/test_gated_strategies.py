"""The gated strategies on constructed cases: each gate fires where it should, hysteresis holds, bad parameters are
refused, and the fits put their thresholds where their docstrings say."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.gating.bundle import GateBundle
from lerobot_dagger.gating.doubt import DoubtSettings
from lerobot_dagger.gating.frames import FrameSet
from lerobot_dagger.gating.networks import GateNetSettings, TwinQ, train_classifier
from lerobot_dagger.schema import ControlSource, Segment
from lerobot_dagger.strategies import (
    EnsembleDAggerConfig,
    LazyDAggerConfig,
    SafeDAggerConfig,
    StepSignals,
    ThriftyDAggerConfig,
    make_strategy,
)

A = np.zeros(14, np.float32)


def _near(d: float) -> np.ndarray:
    """An action at L2 distance `d` from `A`."""
    out = A.copy()
    out[0] = d
    return out


def _signals(x0: float, doubt: float = float("nan")) -> StepSignals:
    return StepSignals(features=np.array([x0, 0.0], np.float32), doubt=doubt)


@pytest.fixture(scope="module")
def unsafe_where_x0_positive():
    """A classifier that says unsafe (P ≈ 1) for features with x0 > 0 and safe (P ≈ 0) for x0 < 0."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 2)).astype(np.float32)
    return train_classifier(x, x[:, 0] > 0, GateNetSettings(steps=400, lr=1e-2, hidden=[16]), seed=0)


def _bundle(strategy: str, thresholds: dict, nets=None) -> GateBundle:
    return GateBundle(strategy, ["observation.state"], {"discrepancy": 0.5, **thresholds}, {}, nets or {})


def test_ensemble_dagger_hands_over_on_high_doubt_or_a_far_action():
    s = make_strategy(EnsembleDAggerConfig(), 1, _bundle("ensemble_dagger", {"chi": 0.01, "tau": 0.3}))
    s.reset(np.random.default_rng(0))
    learner = s.decide(_near(0.1), A, _signals(0, doubt=0.001))
    assert learner.source == ControlSource.POLICY and not learner.labeled
    high_doubt = s.decide(_near(0.1), A, _signals(0, doubt=0.05))
    assert high_doubt.source == ControlSource.EXPERT and high_doubt.intervention and high_doubt.labeled
    assert high_doubt.gate_score == pytest.approx(0.05) and high_doubt.segment == Segment.RECOVERY
    assert s.decide(_near(0.5), A, _signals(0, doubt=0.001)).source == ControlSource.EXPERT  # confident but far
    assert s.decide(_near(0.1), A, _signals(0, doubt=0.001)).source == ControlSource.POLICY
    assert s.episode_stats() == {"steps": 4, "steps_gated": 2, "switches_to_expert": 1, "switches_back": 1}


def test_safe_dagger_takes_over_where_the_classifier_says_unsafe(unsafe_where_x0_positive):
    gate = _bundle("safe_dagger", {"tau": 0.5}, {"classifier": unsafe_where_x0_positive})
    s = make_strategy(SafeDAggerConfig(), 1, gate)
    s.reset(np.random.default_rng(0))
    unsafe = s.decide(A, A, _signals(2.0))  # the actions agree, the classifier decides
    assert unsafe.source == ControlSource.EXPERT and unsafe.gate_score > 0.9
    safe = s.decide(_near(3.0), A, _signals(-2.0))
    assert safe.source == ControlSource.POLICY and safe.gate_score < 0.1


def test_a_takeover_lasts_min_takeover_steps_then_the_gate_decides_again(unsafe_where_x0_positive):
    """One unsafe state, then safe ones: SafeDAgger hands back at once by default, after 3 expert steps with
    `min_takeover_steps=3`; the next takeover is held again (the count restarts), and episodes start afresh."""
    gate = _bundle("safe_dagger", {"tau": 0.5}, {"classifier": unsafe_where_x0_positive})
    sequence = [2.0, -2.0, -2.0, -2.0, -2.0, 2.0, -2.0, -2.0]
    for hold, expected in [(0, "EPPPPEPP"), (3, "EEEPPEEE")]:
        s = make_strategy(SafeDAggerConfig(min_takeover_steps=hold), 1, gate)
        for _ in range(2):
            s.reset(np.random.default_rng(0))
            got = "".join("E" if s.decide(A, A, _signals(x)).source == ControlSource.EXPERT else "P" for x in sequence)
            assert got == expected
            assert s.episode_stats()["switches_to_expert"] == 2


def test_release_window_hands_back_only_after_the_learner_agreed_that_many_steps_in_a_row(unsafe_where_x0_positive):
    """One unsafe state, then safe ones where the learner's action is far (0.9), near (0.1), far, near, near, near
    from the label (the gate's discrepancy threshold is 0.5): SafeDAgger alone hands back at the first safe step;
    with `release_window=2` the far step resets the count and the hand-back comes at the second near step in a row."""
    gate = _bundle("safe_dagger", {"tau": 0.5}, {"classifier": unsafe_where_x0_positive})
    features = [2.0, -2.0, -2.0, -2.0, -2.0, -2.0, -2.0]
    actions = [A, _near(0.9), _near(0.1), _near(0.9), _near(0.1), _near(0.1), _near(0.1)]
    for window, expected in [(0, "EPPPPPP"), (2, "EEEEEPP")]:
        s = make_strategy(SafeDAggerConfig(release_window=window), 1, gate)
        s.reset(np.random.default_rng(0))
        got = "".join("E" if s.decide(a, A, _signals(x)).source == ControlSource.EXPERT else "P"
                      for a, x in zip(actions, features, strict=True))
        assert got == expected
        assert s.episode_stats()["switches_to_expert"] == 1 and s.episode_stats()["switches_back"] == 1


def test_lazy_dagger_hysteresis_holds_between_tau_auto_and_tau_sup(unsafe_where_x0_positive):
    gate = _bundle("lazy_dagger", {"tau_sup": 0.4, "tau_auto": 0.1}, {"classifier": unsafe_where_x0_positive})
    s = make_strategy(LazyDAggerConfig(noise_std=0.05), 1, gate)
    s.reset(np.random.default_rng(0))
    assert s.decide(_near(0.2), A, _signals(-2.0)).source == ControlSource.POLICY
    assert s.decide(_near(0.2), A, _signals(2.0)).source == ControlSource.EXPERT  # the classifier fires
    # the classifier says safe again and the discrepancy is inside the band (τ_auto < 0.2 < τ_sup): the expert stays
    for _ in range(5):
        held = s.decide(_near(0.2), A, _signals(-2.0))
        assert held.source == ControlSource.EXPERT
    executed = s.execute(held, _near(0.2), A)
    assert executed[6] == 0 and executed[13] == 0 and np.abs(executed).max() > 0  # noisy arms, grippers untouched
    assert s.decide(_near(0.05), A, _signals(-2.0)).source == ControlSource.POLICY  # below τ_auto: hand back
    assert s.episode_stats()["switches_to_expert"] == 1 and s.episode_stats()["switches_back"] == 1
    # Under the expert, the hand-back compares the action the learner would plan now, not a stale queued one.
    assert s.decide(_near(0.2), A, _signals(2.0)).source == ControlSource.EXPERT
    fresh = StepSignals(features=np.array([-2.0, 0.0], np.float32), fresh_action=_near(0.05))
    assert s.decide(_near(0.3), A, fresh).source == ControlSource.POLICY


def _thrifty_gate(delta: float = 0.01, beta_risk: float = 0.5) -> GateBundle:
    q = TwinQ(2, 14, [4])
    for head in (q.q1, q.q2):  # Q(s, a) = sigmoid(2 − 4·relu(−x0)): 0.88 at x0 = 2, risky (≈ 0) at x0 = −2
        for p in head.parameters():
            p.data.zero_()
        head[0].weight.data[0, 0] = -1.0
        head[-1].weight.data[0, 0] = -4.0
        head[-1].bias.data[0] = 2.0
    thresholds = {"delta": delta, "beta_risk": beta_risk, "beta_back": 0.3, "agree_sq": 0.01}
    return _bundle("thrifty_dagger", thresholds, {"q": q.eval()})


def test_thrifty_dagger_switches_to_novelty_to_risk_and_back():
    s = make_strategy(ThriftyDAggerConfig(refit=False), 1, _thrifty_gate())
    s.reset(np.random.default_rng(0))
    assert s.decide(A, A, _signals(2.0, doubt=0.001)).source == ControlSource.POLICY  # familiar, safe
    assert s.decide(A, A, _signals(2.0, doubt=0.1)).source == ControlSource.EXPERT  # novel
    assert s.decide(_near(0.5), A, _signals(2.0, doubt=0.001)).source == ControlSource.EXPERT  # disagrees: holds
    assert s.decide(_near(0.05), A, _signals(2.0, doubt=0.001)).source == ControlSource.POLICY  # agrees, safe: back
    assert s.decide(A, A, _signals(-2.0, doubt=0.001)).source == ControlSource.EXPERT  # risky
    assert s.decide(A, A, _signals(-2.0, doubt=0.001)).source == ControlSource.EXPERT  # agrees but still risky
    stats = s.episode_stats()
    assert (stats["switches_to_novelty"], stats["switches_to_risk"], stats["switches_back"]) == (1, 1, 1)


def test_thrifty_dagger_refits_its_thresholds_after_every_episode():
    s = make_strategy(ThriftyDAggerConfig(alpha=0.1), 1, _thrifty_gate(delta=1.0, beta_risk=1.0))
    rng = np.random.default_rng(0)
    s.reset(rng)
    doubts = rng.uniform(0, 0.02, size=200)
    for d in doubts:
        s.decide(A, A, _signals(2.0, doubt=float(d)))
    s.reset(rng)
    assert s.thresholds["delta"] == pytest.approx(np.quantile(doubts, 0.9, method="higher"))
    assert not s.config.episodes_independent  # so its rounds are collected in one process, in order


@pytest.mark.parametrize(("config", "field"), [
    (lambda: EnsembleDAggerConfig(doubt=DoubtSettings(estimator="ensemble", members=1)), "doubt.members=1"),
    (lambda: ThriftyDAggerConfig(alpha=0.0), "strategy.alpha=0.0"),
    (lambda: ThriftyDAggerConfig(alpha=1.0), "strategy.alpha=1.0"),
    (lambda: LazyDAggerConfig(tau_sup=0.2, tau_auto=0.2), "strategy.tau_auto=0.2"),
    (lambda: LazyDAggerConfig(auto_ratio=1.0), "strategy.auto_ratio=1.0"),
    (lambda: LazyDAggerConfig(noise_std=-0.1), "strategy.noise_std=-0.1"),
    (lambda: SafeDAggerConfig(unsafe_fraction=0.0), "strategy.unsafe_fraction=0.0"),
    (lambda: LazyDAggerConfig(min_takeover_steps=-1), "strategy.min_takeover_steps=-1"),
    (lambda: SafeDAggerConfig(release_window=-2), "strategy.release_window=-2"),
])
def test_bad_parameters_are_refused_naming_the_field(config, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config().validate()


def test_a_gated_strategy_without_its_gate_is_refused():
    with pytest.raises(ConfigError, match="needs the gate"):
        make_strategy(SafeDAggerConfig(), 1)
    with pytest.raises(ConfigError, match="fit by 'lazy_dagger'"):
        make_strategy(SafeDAggerConfig(), 1, _bundle("lazy_dagger", {}))


def _frame_set(n_eps: int = 10, t: int = 50, seed: int = 0) -> FrameSet:
    rng = np.random.default_rng(seed)
    n = n_eps * t
    episode = np.repeat(np.arange(n_eps), t)
    features = rng.normal(size=(n, 2)).astype(np.float32)
    expert = np.zeros((n, 14), np.float32)
    proposal = expert.copy()
    proposal[:, 0] = np.abs(features[:, 0])  # the learner is off where |x0| is large
    last = np.r_[episode[1:] != episode[:-1], True]
    intervention = np.zeros(n, bool)
    intervention[5::t] = True
    return FrameSet(episode=episode, frame_index=np.tile(np.arange(t), n_eps), round=np.zeros(n, int),
                    feature_keys=["observation.state"], features=features, expert=expert, executed=expert,
                    proposal=proposal, intervention=intervention, last=last, success=(episode % 2 == 0)[episode],
                    doubt=rng.uniform(size=n))


def test_fits_put_thresholds_where_their_rates_say():
    frames = _frame_set()
    d = frames.discrepancy
    safe = SafeDAggerConfig(unsafe_fraction=0.2, gate_net=GateNetSettings(steps=300)).fit_gate(frames, seed=0)
    assert np.mean(d > safe.thresholds["tau"]) == pytest.approx(0.2, abs=0.01)
    assert safe.metrics["val_auroc"] > 0.9  # |x0| is learnable from the features
    lazy = LazyDAggerConfig(auto_ratio=0.25, gate_net=GateNetSettings(steps=50)).fit_gate(frames, seed=0)
    assert lazy.thresholds["tau_auto"] == pytest.approx(0.25 * lazy.thresholds["tau_sup"])
    ens = EnsembleDAggerConfig(chi_rate=0.1, tau_rate=0.3).fit_gate(frames, seed=0)
    assert np.mean(frames.doubt > ens.thresholds["chi"]) == pytest.approx(0.1, abs=0.01)
    onsets = EnsembleDAggerConfig(chi_from_onsets=True).fit_gate(frames, seed=0)
    at_onsets = frames.doubt[frames.intervention]
    assert onsets.thresholds["chi"] == pytest.approx(at_onsets[-(len(at_onsets) // 4):].mean())
    thrifty = ThriftyDAggerConfig(alpha=0.05, gate_net=GateNetSettings(steps=100)).fit_gate(frames, seed=0)
    assert np.mean(frames.doubt > thrifty.thresholds["delta"]) == pytest.approx(0.05, abs=0.01)
    assert thrifty.thresholds["agree_sq"] == pytest.approx(np.mean(d**2))
