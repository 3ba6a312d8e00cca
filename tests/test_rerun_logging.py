"""Rerun logging of DAgger frames (`lerobot_dagger.rerun_logging`): a live recording written to a real `.rrd`
and read back with rerun's own reader."""

from __future__ import annotations

import pytest
from fixtures import EPISODES, read_blueprint, read_entities, record_live

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.rerun_logging import LiveView, threshold_params


def test_live_view_running_index_thresholds_and_success(tmp_path):
    live_path = record_live(tmp_path / "live.rrd")
    live = read_entities(live_path)
    total = sum(n for n, _ in EPISODES)
    iv = live["control/intervention"]["scalars"]
    assert [r[1] for r in iv] == list(range(total))  # running index across episodes
    assert [r[0] for r in iv] == [i for n, _ in EPISODES for i in range(n)]
    # Thresholds: one horizontal line per threshold-like param, none for beta.
    assert {k for k in live if k.startswith("gate/threshold/")} == {
        "gate/threshold/tau_sup", "gate/threshold/tau_auto", "gate/threshold/threshold"}
    assert {v[0] for *_, v in live["gate/threshold/tau_auto"]["scalars"]} == {0.2}
    assert len(live["gate/threshold/tau_auto"]["scalars"]) == total
    # Success markers on each episode's last frame.
    assert [(r[0], r[1]) for r in live["control/success"]["scalars"]] == [(11, 11), (8, 20)]
    views = read_blueprint(live_path)
    assert ("timeline", "index", "") in views and any(o == "control" for *_, o in views)


def test_threshold_params_picks_threshold_like_numbers():
    params = {"threshold": 0.1, "tau_sup": 0.05, "thr": 2, "beta": 0.5, "flag_thresh": True,
              "nested": {"release_threshold": 0.2}, "tau_auto": float("nan")}
    assert threshold_params(params) == {"threshold": 0.1, "tau_sup": 0.05, "thr": 2.0, "nested.release_threshold": 0.2}
    assert threshold_params(None) == {}


def test_live_view_without_display_or_save_path_is_an_error():
    with pytest.raises(ConfigError, match="nowhere to log"):
        LiveView("lerobot_dagger_test", save_path=None, spawn=False)
