"""The gates' parts: thresholds fit from data, the online refit, AUROC, gate networks, saved bundles, doubt."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.gating.bundle import GateBundle, bundle_hash
from lerobot_dagger.gating.doubt import DoubtSettings, action_variance
from lerobot_dagger.gating.frames import CrossFitSettings, fold_of
from lerobot_dagger.gating.networks import GateNetSettings, Transitions, predict, train_classifier, train_twin_q
from lerobot_dagger.gating.thresholds import OnlineQuantile, auroc, upper_quantile


def test_upper_quantile_puts_the_rate_above():
    values = np.random.default_rng(0).normal(size=10_000)
    tau = upper_quantile(values, 0.2)
    assert np.mean(values > tau) == pytest.approx(0.2, abs=0.002)
    with pytest.raises(ConfigError, match="rate=1.5"):
        upper_quantile(values, 1.5)


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.2])
def test_online_refit_meets_the_target_rate_on_a_stream(alpha):
    """ThriftyDAgger's refit after every 100-step episode keeps the fraction of gated steps within ±20% of α over
    10,000 steps of a score stream whose episodes differ (a per-episode offset, correlated steps within one)."""
    rng = np.random.default_rng(1)
    refit = OnlineQuantile(alpha, initial=10.0)  # a bad initial threshold: nothing gated until the first refit
    gated = 0
    for _episode in range(100):
        offset = rng.exponential(0.5)
        for _step in range(100):
            score = offset + rng.gamma(2.0)
            gated += score > refit.threshold
            refit.observe(score)
        refit.refit()
    assert abs(gated / 10_000 - alpha) <= 0.2 * alpha


def test_auroc_orders_and_ties():
    assert auroc([0.1, 0.2, 0.8, 0.9], [False, False, True, True]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [False, False, True, True]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [False, True, False, True]) == 0.5
    assert np.isnan(auroc([0.1, 0.2], [True, True]))


def test_classifier_learns_a_separable_gate_and_reloads_bit_identical(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)).astype(np.float32)
    y = x[:, 0] > 0.5
    clf = train_classifier(x, y, GateNetSettings(steps=300, lr=1e-2, hidden=[16]), seed=0)
    p = predict(clf, x)
    assert np.mean((p > 0.5) == y) > 0.95
    assert auroc(p, y) > 0.99
    bundle = GateBundle("safe_dagger", ["observation.state"], {"tau": 0.5}, {"n": 1}, {"classifier": clf})
    bundle.save(tmp_path / "gate")
    again = GateBundle.load(tmp_path / "gate", "safe_dagger")
    np.testing.assert_array_equal(predict(again.nets["classifier"], x), p)
    assert again.thresholds == {"tau": 0.5} and again.feature_keys == ["observation.state"]
    assert bundle_hash(tmp_path / "gate") == bundle_hash(bundle.save(tmp_path / "gate2"))
    with pytest.raises(FileNotFoundError, match="fit by 'safe_dagger'"):
        GateBundle.load(tmp_path / "gate", "lazy_dagger")


def test_same_seed_same_classifier():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 2)).astype(np.float32)
    y = x[:, 1] > 0
    a, b = (predict(train_classifier(x, y, GateNetSettings(steps=50, hidden=[8]), seed=3), x) for _ in range(2))
    np.testing.assert_array_equal(a, b)


def test_twin_q_separates_successful_from_failing_episodes(tmp_path):
    """Two kinds of 20-step episodes: x0 = +1 always succeeds, x0 = −1 never does; Q learns it by TD."""
    n, t = 40, 20
    kind = np.repeat(np.arange(n) % 2 == 0, t)
    x = np.stack([np.where(kind, 1.0, -1.0), np.tile(np.arange(t) / t, n)], axis=1).astype(np.float32)
    last = np.tile(np.arange(t) == t - 1, n)
    nxt = np.arange(n * t) + 1
    nxt[last] = np.flatnonzero(last)
    a = np.zeros((n * t, 2), np.float32)
    data = Transitions(x=x, a=a, r=(last & kind).astype(np.float32), x_next=x[nxt], a_next=a[nxt],
                       done=last.astype(np.float32))
    q = train_twin_q(data, GateNetSettings(steps=300, lr=1e-2, hidden=[32]), gamma=0.99, polyak=0.9, seed=0)
    values = predict(q, x, a)
    assert values[kind].mean() > 0.7 and values[~kind].mean() < 0.2
    bundle = GateBundle("thrifty_dagger", ["observation.state"], {}, {}, {"q": q})
    again = GateBundle.load(bundle.save(tmp_path / "g"))
    np.testing.assert_array_equal(predict(again.nets["q"], x, a), values)


def test_doubt_is_the_mean_per_dim_variance():
    candidates = np.array([[[0.0, 1.0]], [[2.0, 1.0]]])  # 2 candidates, 1 state, 2 dims
    np.testing.assert_allclose(action_variance(candidates), [0.5])  # var(0, 2) = 1, var(1, 1) = 0


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"members": 1}, "doubt.members=1"), ({"passes": 1}, "doubt.passes=1"), ({"estimator": "bayes"}, "estimator"),
])
def test_bad_doubt_settings_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        DoubtSettings(**kwargs).validate()


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"hidden": []}, "gate_net.hidden"), ({"steps": 0}, "gate_net.steps"), ({"lr": -1.0}, "gate_net.lr"),
    ({"val_fraction": 1.0}, "gate_net.val_fraction"),
])
def test_bad_gate_net_settings_are_refused(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        GateNetSettings(**kwargs).validate()


@pytest.mark.parametrize("folds", [1, -2, True, 2.0])
def test_bad_cross_fit_folds_are_refused(folds):
    with pytest.raises(ConfigError, match="cross_fit.folds="):
        CrossFitSettings(folds=folds).validate()


@pytest.mark.parametrize("fraction", [0, -0.5, 1.5, True, "half"])
def test_bad_cross_fit_steps_fractions_are_refused(fraction):
    with pytest.raises(ConfigError, match="cross_fit.steps_fraction="):
        CrossFitSettings(folds=2, steps_fraction=fraction).validate()


def test_fold_steps_round_up_and_never_reach_zero():
    assert [CrossFitSettings(folds=2, steps_fraction=f).fold_steps(1500) for f in (1.0, 0.5, 0.07, 1e-9)] == [
        1500, 750, 105, 1]


def test_an_episode_keeps_its_fold_as_the_aggregate_grows():
    np.testing.assert_array_equal(fold_of([0, 1, 2, 3, 4], 2), [0, 1, 0, 1, 0])
    np.testing.assert_array_equal(fold_of([0, 1, 2], 3), fold_of([0, 1, 2, 3, 4, 5], 3)[:3])
