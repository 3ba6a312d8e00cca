"""Dataset replay in rerun (`lerobot_dagger.dataset_view`): write real `.rrd` files and read them back with
rerun's own reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures import EPISODES, make_dataset, read_blueprint, read_entities, record_live

from lerobot_dagger import provenance
from lerobot_dagger.dataset_view import visualize
from lerobot_dagger.errors import EpisodeNotFoundError, MissingFeaturesError
from lerobot_dagger.schema import MOTOR_NAMES


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("viz") / "tiny_dagger")


def test_episode_rrd_has_interventions_and_overlays(dataset, tmp_path):
    out = visualize(dataset, episode=1, save=tmp_path / "ep1.rrd")
    assert out == tmp_path / "ep1.rrd" and out.stat().st_size > 0
    ents = read_entities(out)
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
    views = read_blueprint(visualize(dataset, episode=0, save=tmp_path / "ep0.rrd"))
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
    rnd = read_entities(visualize(dataset, round=0, save=tmp_path / "r0.rrd"))
    assert len(rnd["control/intervention"]["scalars"]) == EPISODES[0][0]
    live = read_entities(record_live(tmp_path / "live.rrd"))
    # Same entity set as the offline replay (the live view adds the thresholds of its params).
    offline = {k for k in rnd if not k.startswith("gate/threshold/") and k != "__properties"}
    assert offline <= set(live)


def test_bad_episode_and_round_give_clear_errors(dataset, tmp_path):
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

    plain = make_dataset(tmp_path / "plain", dagger=False)
    with pytest.raises(MissingFeaturesError, match="has no DAgger features"):
        visualize(plain, episode=0, save=tmp_path / "p.rrd")

    # Stock `lerobot-dataset-viz --save 1` on a dataset written by this product (same code path as the CLI).
    ds = LeRobotDataset("local/tiny_dagger", root=dataset, episodes=[0])
    out = visualize_dataset(ds, 0, num_workers=0, save=True, output_dir=tmp_path / "stock")
    assert out is not None and out.stat().st_size > 0
    ents = read_entities(out)
    assert len(ents["action"]["scalars"]) == EPISODES[0][0]


def test_sidecar_metadata_thresholds_and_success(tmp_path):
    """With the per-episode sidecar (read through `provenance.read_episode_table`): strategy text, threshold
    lines, success marker."""
    root = make_dataset(tmp_path / "with_sidecar")
    params = {"threshold": 0.3, "release_threshold": 0.1, "window": 3}
    rows = []
    for ep, (n, _) in enumerate(EPISODES):
        meta = provenance.EpisodeMeta(round=ep, strategy="hg_dagger", strategy_params=params, success=ep == 1,
                                    **dict.fromkeys(provenance.COUNT_FIELDS, 0))
        rows.append(provenance.sidecar_row(ep, n, "insert the peg", meta))
    provenance.write_sidecar(root, rows)

    n = EPISODES[1][0]
    ents = read_entities(visualize(root, episode=1, save=tmp_path / "s.rrd"))
    assert {k for k in ents if k.startswith("gate/threshold/")} == {"gate/threshold/threshold",
                                                                   "gate/threshold/release_threshold"}
    assert [v[0] for *_, v in ents["gate/threshold/threshold"]["scalars"]] == [0.3] * n
    assert [r[0] for r in ents["control/success"]["scalars"]] == [n - 1]
    assert "SeriesPoints:markers" in ents["control/success"]["components"]
    final = ents["meta/episode"]["texts"][-1]
    assert "hg_dagger" in final and "**success**" in final and "round 1" in final
