"""Rerun views: write real `.rrd` files and read them back with rerun's own reader (`rerun.experimental.RrdReader`)."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from lerobot_dagger.schema import ControlSource, Segment, dagger_features, observation_features

FPS = 50
# Two episodes; per episode: length, frames [a, b) where the expert intervenes.
EPISODES = [(12, (4, 8)), (9, (2, 5))]


def _frame(rng: np.random.Generator, i: int, span: tuple[int, int], rnd: int, *, dagger: bool = True) -> dict:
    iv = span[0] <= i < span[1]
    frame = {
        "observation.state": rng.normal(size=14).astype(np.float32),
        "observation.environment_state": rng.normal(size=7).astype(np.float32),
        "observation.images.top": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
        "action": rng.normal(size=14).astype(np.float32),
    }
    if dagger:
        frame |= {
            "intervention": np.array([iv]),
            "control_source": np.array([int(ControlSource.EXPERT if iv else ControlSource.POLICY)]),
            "expert_labeled": np.array([iv]),
            "policy_action": rng.normal(size=14).astype(np.float32),
            # The expert is only asked while it intervenes: NaN elsewhere (must show as gaps).
            "expert_action": (rng.normal(size=14) if iv else np.full(14, np.nan)).astype(np.float32),
            "executed_action": rng.normal(size=14).astype(np.float32),
            "gate_score": np.array([i / 10], np.float32),
            "segment": np.array([int(Segment.RECOVERY if iv else Segment.NONE)]),
            "dagger_round": np.array([rnd]),
        }
    return frame


def _make_dataset(root: Path, *, dagger: bool = True) -> Path:
    from lerobot.datasets import LeRobotDataset

    features = observation_features(7, {"top": (48, 64)}, use_videos=False)
    features |= dagger_features() if dagger else {"action": dagger_features()["action"]}
    ds = LeRobotDataset.create(repo_id=f"local/{root.name}", root=root, fps=FPS, features=features,
                               robot_type="aloha", use_videos=False)
    rng = np.random.default_rng(0)
    for ep, (n, span) in enumerate(EPISODES):
        for i in range(n):
            ds.add_frame(_frame(rng, i, span, rnd=ep, dagger=dagger) | {"task": "insert the peg"})
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return _make_dataset(tmp_path_factory.mktemp("viz") / "tiny_dagger")


def _read(path: Path) -> dict[str, dict[str, list]]:
    """entity path → {"scalars": [(frame_index, index, value)], "clears": [...], "components": set, ...}."""
    from rerun.experimental import RrdReader

    out: dict[str, dict] = defaultdict(lambda: {"scalars": [], "clears": [], "components": set(), "texts": []})
    for chunk in RrdReader(path).stream():
        e = out[chunk.entity_path.lstrip("/")]
        for row in chunk.to_record_batch().to_pylist():
            e["components"] |= {k for k in row if ":" in k and row[k] is not None}
            t = (row.get("frame_index"), row.get("index"))
            if row.get("Scalars:scalars") is not None:
                e["scalars"].append((*t, row["Scalars:scalars"]))
            if row.get("Clear:is_recursive") is not None:
                e["clears"].append(t)
            for key in ("TextDocument:text", "TextLog:text"):
                if row.get(key) is not None:
                    e["texts"].append(row[key][0])
    for e in out.values():
        e["scalars"].sort(key=lambda r: (r[1] is None, r[1], r[0]))
    return out


def _read_blueprint(path: Path) -> list[tuple[str, str, str]]:
    """(view class, display name, origin) of every view in the file's blueprint, plus ("timeline", name, "")."""
    from rerun.experimental import RrdReader

    reader = RrdReader(path)
    (bp_store,) = reader.blueprints()
    views = []
    for chunk in reader.stream(store=bp_store):
        for row in chunk.to_record_batch().to_pylist():
            if row.get("ViewBlueprint:class_identifier"):
                views.append((row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:display_name"][0],
                              row["ViewBlueprint:space_origin"][0]))
            if row.get("TimePanelBlueprint:timeline"):
                views.append(("timeline", row["TimePanelBlueprint:timeline"][0], ""))
    return views


def test_episode_rrd_has_interventions_and_overlays(dataset, tmp_path):
    from lerobot_dagger.rerun_view import visualize

    out = visualize(dataset, episode=1, save=tmp_path / "ep1.rrd")
    assert out == tmp_path / "ep1.rrd" and out.stat().st_size > 0
    ents = _read(out)
    n, (a, b) = EPISODES[1]

    # Intervention timeline: one 0/1 value per frame, 1 exactly in the intervention window.
    iv = ents["control/intervention"]["scalars"]
    assert [r[0] for r in iv] == list(range(n))
    assert [v[0] for *_, v in iv] == [float(a <= i < b) for i in range(n)]
    # Shaded segments: expert bar on exactly the intervention frames, cleared right after; policy bar elsewhere.
    assert [r[0] for r in ents["control/source/expert"]["scalars"]] == list(range(a, b))
    assert (b, EPISODES[0][0] + b) in ents["control/source/expert"]["clears"]
    assert [r[0] for r in ents["control/source/policy"]["scalars"]] == [i for i in range(n) if not a <= i < b]
    assert [r[0] for r in ents["control/segment/recovery"]["scalars"]] == list(range(a, b))
    assert [r[0] for r in ents["control/expert_labeled"]["scalars"]] == list(range(a, b))
    # Global index continues LeRobot's: episode 1 starts after episode 0's frames.
    assert iv[0][1] == EPISODES[0][0]

    # Action overlays per joint: executed and policy every frame, expert only where it was asked.
    from lerobot_dagger.schema import MOTOR_NAMES

    for joint in MOTOR_NAMES:
        assert len(ents[f"joints/{joint}/executed"]["scalars"]) == n
        assert len(ents[f"joints/{joint}/policy"]["scalars"]) == n
        assert len(ents[f"joints/{joint}/state"]["scalars"]) == n
        assert [r[0] for r in ents[f"joints/{joint}/expert"]["scalars"]] == list(range(a, b))
        assert "SeriesLines:names" in ents[f"joints/{joint}/expert"]["components"]
    # Values are the dataset's (float32 → float64).
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/tiny_dagger", root=dataset, episodes=[1])
    got = [v[0] for *_, v in ents[f"joints/{MOTOR_NAMES[3]}/executed"]["scalars"]]
    np.testing.assert_allclose(got, [float(ds[i]["executed_action"][3]) for i in range(n)], rtol=1e-6)

    assert len(ents["camera/top"]["scalars"]) == 0 and "Image:buffer" in ents["camera/top"]["components"]
    assert len(ents["gate/score"]["scalars"]) == n
    # Metadata text and event log: round (from the per-frame dagger_round) and the two handovers.
    assert any("round 1" in t for t in ents["meta/episode"]["texts"])
    assert sum("→" in t for t in ents["events"]["texts"]) == 2


def test_blueprint_holds_expected_views(dataset, tmp_path):
    from lerobot_dagger.rerun_view import visualize
    from lerobot_dagger.schema import MOTOR_NAMES

    views = _read_blueprint(visualize(dataset, episode=0, save=tmp_path / "ep0.rrd"))
    origins = {origin: (cls, name) for cls, name, origin in views}
    assert origins["camera/top"][0] == "2D"
    assert origins["control"][0] == "TimeSeries"
    assert origins["gate"][0] == "TimeSeries"
    assert origins["meta/episode"][0] == "TextDocument"
    assert origins["events"][0] == "TextLog"
    assert origins["environment_state"][0] == "TimeSeries"
    assert {f"joints/{j}" for j in MOTOR_NAMES} <= set(origins)
    assert ("timeline", "frame_index", "") in views


def test_round_replay_and_live_view_share_layout(dataset, tmp_path):
    from lerobot_dagger.rerun_view import LiveView, visualize

    rnd = _read(visualize(dataset, round=0, save=tmp_path / "r0.rrd"))
    assert len(rnd["control/intervention"]["scalars"]) == EPISODES[0][0]

    # Live: two episodes with threshold params, logged as the loop would.
    rng = np.random.default_rng(1)
    live_path = tmp_path / "live.rrd"
    with LiveView("lerobot_dagger_test", save_path=live_path, spawn=True) as view:  # no display here: saves
        for ep, (n, span) in enumerate(EPISODES):
            view.start_episode({"episode_index": ep, "round": 2, "strategy": "ensemble_dagger",
                                "params": {"tau_sup": 0.05, "tau_auto": 0.2, "beta": 0.5, "threshold": 0.1}})
            for i in range(n):
                view.log_frame(_frame(rng, i, span, rnd=2), step=i)
            view.end_episode(success=ep == 0)
    live = _read(live_path)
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
    # Same entity set as the offline replay (the live view adds the thresholds of its params).
    offline = {k for k in rnd if not k.startswith("gate/threshold/") and k != "__properties"}
    assert offline <= set(live)
    views = _read_blueprint(live_path)
    assert ("timeline", "index", "") in views and any(o == "control" for *_, o in views)


def test_bad_episode_and_round_give_clear_errors(dataset, tmp_path):
    from lerobot_dagger.errors import EpisodeNotFoundError
    from lerobot_dagger.rerun_view import visualize

    with pytest.raises(EpisodeNotFoundError, match=r"episode 7 not in dataset .*\(episodes 0–1\)"):
        visualize(dataset, episode=7, save=tmp_path / "x.rrd")
    with pytest.raises(EpisodeNotFoundError, match=r"round 5 not in dataset .*\(rounds 0–1\)"):
        visualize(dataset, round=5, save=tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()


def test_cli_viz_errors_and_writes(dataset, tmp_path, capsys):
    from lerobot_dagger.cli import main

    assert main(["viz", str(dataset), "--episode", "9", "--save", str(tmp_path / "x.rrd")]) == 2
    assert "episode 9 not in dataset" in capsys.readouterr().err
    assert main(["viz", str(tmp_path / "nope")]) == 2
    assert "no LeRobot dataset at" in capsys.readouterr().err
    assert main(["viz", str(dataset), "--round", "1", "--save", str(tmp_path / "r1.rrd")]) == 0
    assert (tmp_path / "r1.rrd").stat().st_size > 0


def test_plain_dataset_is_rejected_but_ours_opens_in_stock_viewer(dataset, tmp_path):
    from lerobot.datasets import LeRobotDataset
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    from lerobot_dagger.errors import MissingFeaturesError
    from lerobot_dagger.rerun_view import visualize

    plain = _make_dataset(tmp_path / "plain", dagger=False)
    with pytest.raises(MissingFeaturesError, match="has no DAgger features"):
        visualize(plain, episode=0, save=tmp_path / "p.rrd")

    # Stock `lerobot-dataset-viz --save 1` on a dataset written by this product (same code path as the CLI).
    ds = LeRobotDataset("local/tiny_dagger", root=dataset, episodes=[0])
    out = visualize_dataset(ds, 0, num_workers=0, save=True, output_dir=tmp_path / "stock")
    assert out is not None and out.stat().st_size > 0
    ents = _read(out)
    assert len(ents["action"]["scalars"]) == EPISODES[0][0]


def test_sidecar_metadata_thresholds_and_success(tmp_path):
    """With the per-episode sidecar (rounds.read_episode_table): strategy text, threshold lines, success marker."""
    recorder = pytest.importorskip("lerobot_dagger.recorder")
    from lerobot_dagger.rerun_view import visualize

    root = _make_dataset(tmp_path / "with_sidecar")
    params = {"threshold": 0.3, "release_threshold": 0.1, "window": 3}
    rows = []
    for ep, (n, _) in enumerate(EPISODES):
        meta = recorder.EpisodeMeta(round=ep, strategy="hg_dagger", strategy_params=params, success=ep == 1,
                                    **{k: 0 for k in recorder.COUNT_FIELDS})
        rows.append(recorder.sidecar_row(ep, n, "insert the peg", meta))
    recorder.write_sidecar(root, rows)

    n = EPISODES[1][0]
    ents = _read(visualize(root, episode=1, save=tmp_path / "s.rrd"))
    assert {k for k in ents if k.startswith("gate/threshold/")} == {"gate/threshold/threshold",
                                                                   "gate/threshold/release_threshold"}
    assert [v[0] for *_, v in ents["gate/threshold/threshold"]["scalars"]] == [0.3] * n
    assert [r[0] for r in ents["control/success"]["scalars"]] == [n - 1]
    assert "SeriesPoints:markers" in ents["control/success"]["components"]
    final = ents["meta/episode"]["texts"][-1]
    assert "hg_dagger" in final and "**success**" in final and "round 1" in final
