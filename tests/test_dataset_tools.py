"""Dataset surgery: aggregation with plain demos, rollout import, deletion, round datasets, stock lerobot-train on
the result."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures import PLAIN_FEATURES as PLAIN
from fixtures import STATE_FEATURES as FEATS
from fixtures import env_episodes, plain_dataset, resumed_dataset

from lerobot_dagger import schema
from lerobot_dagger.dataset_tools import aggregate, delete_episodes, import_rollout_dataset, training_dataset
from lerobot_dagger.errors import DatasetMismatchError
from lerobot_dagger.provenance import EpisodeMeta, episodes_up_to_round, read_episode_table, round_table
from lerobot_dagger.recorder import DaggerRecorder

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def frames():
    return env_episodes(2)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, frames):
    base = tmp_path_factory.mktemp("rounds")
    rng = np.random.default_rng(0)
    demo = plain_dataset(base / "demo", PLAIN, 2, rng)
    roll = plain_dataset(base / "roll", {**PLAIN, "intervention": {"dtype": "bool", "shape": (1,), "names": None}}, 1,
                         rng, True)
    return {"base": base, "demo": demo, "roll": roll, "dagger": resumed_dataset(base / "dagger", frames)}


def test_training_dataset_selects_rounds(datasets):
    ds = training_dataset(datasets["dagger"], rounds=[2])
    assert ds.num_episodes == 1 and len(ds) == 30
    assert training_dataset(datasets["dagger"], up_to=1).num_episodes == 2
    with pytest.raises(ValueError, match="exactly one"):
        training_dataset(datasets["dagger"], rounds=[1], up_to=1)


def test_aggregate_demo_with_rounds_backfills(datasets):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.dataset_tools import delete_episodes

    out = datasets["base"] / "merged"
    aggregate([datasets["demo"], datasets["dagger"]], out, repo_id="local/merged")
    t = read_episode_table(out)
    assert t["dagger_round"].tolist() == [0, 0, 1, 1, 2]
    assert t["strategy"].tolist() == ["imported", "imported", "hg_dagger", "hg_dagger", "hg_dagger"]
    assert t["seed"].tolist()[2:] == [0, 1, 5] and t["source"][0] == "dataset:local/demo/0"
    r = round_table(out)
    assert r["expert_labels"].tolist() == [0, 20, 10] and r["interventions"].tolist() == [0, 2, 1]
    ds = LeRobotDataset("local/merged", root=out, video_backend="pyav")
    assert ds.num_episodes == 5 and len(ds) == 130
    demo0 = ds[0]
    assert not bool(demo0["intervention"]) and int(demo0["control_source"]) == int(schema.ControlSource.DATASET)
    assert not bool(demo0["expert_labeled"]) and bool(np.isnan(demo0["policy_action"].numpy()).all())
    assert bool(np.isnan(demo0["expert_action"].numpy()).all())  # the plugin's expert never labelled it
    np.testing.assert_array_equal(demo0["executed_action"].numpy(), demo0["action"].numpy())
    assert bool(np.isnan(ds[40]["expert_action"].numpy()).all())  # NaN survives LeRobot's aggregation
    assert ds.meta.features["action"]["names"] == FEATS["action"]["names"]
    # LeRobot's own edit tools still work on the merge of a resumed source (the meta pointer bug is repaired).
    d = delete_episodes(ds, [0], output_dir=datasets["base"] / "merged_del", repo_id="local/merged_del")
    assert d.num_episodes == 4


def test_import_rollout_dataset(datasets):
    out = import_rollout_dataset(datasets["roll"], datasets["base"] / "imported", repo_id="local/imp", dagger_round=3)
    t = read_episode_table(out)
    assert t["dagger_round"].tolist() == [3] and t["n_interventions"].tolist() == [1]
    assert t["n_expert_labels"].tolist() == [7] and t["strategy"].tolist() == ["lerobot_rollout_dagger"]
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/imp", root=out, video_backend="pyav")
    assert int(ds[6]["control_source"]) == int(schema.ControlSource.HUMAN) and bool(ds[6]["expert_labeled"])
    assert int(ds[0]["control_source"]) == int(schema.ControlSource.POLICY)
    assert bool(np.isnan(ds[0]["expert_action"].numpy()).all())


def test_aggregate_refuses_mismatched_features(datasets, tmp_path):
    bad = tmp_path / "bad"
    from lerobot.datasets import LeRobotDataset

    feats = {"observation.state": {"dtype": "float32", "shape": (7,), "names": None}, "action": PLAIN["action"]}
    ds = LeRobotDataset.create(
        repo_id="local/bad", fps=50, features=feats, root=bad, robot_type="aloha", use_videos=False
    )
    for _ in range(3):
        ds.add_frame({"observation.state": np.zeros(7, np.float32), "action": np.zeros(14, np.float32), "task": "x"})
    ds.save_episode()
    ds.finalize()
    with pytest.raises(DatasetMismatchError, match="observation.state"):
        aggregate([datasets["dagger"], bad], tmp_path / "never", repo_id="local/never")
    assert not (tmp_path / "never").exists()


def test_stock_lerobot_train_runs_on_the_merged_dataset(datasets, tmp_path):
    out = datasets["base"] / "merged"
    if not out.exists():
        aggregate([datasets["demo"], datasets["dagger"]], out, repo_id="local/merged")
    cmd = [
        str(BIN / "lerobot-train"),
        "--dataset.repo_id=local/merged",
        f"--dataset.root={out}",
        "--policy.type=act",
        "--policy.dim_model=32",
        "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1",
        "--policy.chunk_size=5",
        "--policy.n_action_steps=5",
        "--policy.pretrained_backbone_weights=null",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--steps=3",
        "--batch_size=2",
        "--num_workers=0",
        "--dataset.video_backend=pyav",
        "--env_eval_freq=0",
        "--save_checkpoint=false",
        f"--output_dir={tmp_path / 'train'}",
        "--wandb.enable=false",
        f"--dataset.episodes={episodes_up_to_round(out, 1)}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "step:3" in (res.stdout + res.stderr).replace(" ", "") or "End of training" in res.stdout + res.stderr


def test_delete_episodes_carries_the_episode_table(datasets, frames, tmp_path):
    import warnings

    from lerobot.datasets import LeRobotDataset

    src = datasets["dagger"]  # episodes 0, 1 (round 1, seeds 0, 1), 2 (round 2, seed 5); a resumed dataset
    before = {p: p.stat().st_mtime_ns for p in src.rglob("*")}
    with pytest.raises(ValueError):
        delete_episodes(src, [7], tmp_path / "never")
    out = delete_episodes(src, [1], tmp_path / "del")
    assert {p: p.stat().st_mtime_ns for p in src.rglob("*")} == before  # the source is untouched
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the sidecar is consistent: no fallback to the derived table
        t = read_episode_table(out)
    assert t["episode_index"].tolist() == [0, 1] and t["dagger_round"].tolist() == [1, 2]
    assert t["seed"].tolist() == [0, 5] and t["strategy"].tolist() == ["hg_dagger", "hg_dagger"]
    assert t["length"].tolist() == [30, 30] and t["n_interventions"].tolist() == [1, 1]
    ds = LeRobotDataset("local/dagger_del", root=out, video_backend="pyav")
    assert ds.num_episodes == 2 and len(ds) == 60 and int(ds[45]["dagger_round"]) == 2
    assert bool(np.isnan(ds[31]["expert_action"].numpy()).all())  # NaN ("absent") survives
    with DaggerRecorder.open(out) as rec:  # the result is a valid recorder dataset: append to it
        for fr in frames[1]:
            rec.add_frame(fr)
        rec.save_episode(EpisodeMeta(round=3))
    assert read_episode_table(out)["dagger_round"].tolist() == [1, 2, 3]


def _frames(root: Path):
    from fixtures import data_frames

    return data_frames(root).sort_values("index").reset_index(drop=True)


def test_merge_command_reports_what_it_backfills_and_keeps_every_value(datasets, capsys):
    from lerobot_dagger.cli import main

    out = datasets["base"] / "merged_cli"
    assert main(["merge", str(datasets["demo"]), str(datasets["dagger"]), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{datasets['demo']}: 2 episodes, 40 frames: backfilled as imported demonstrations" in printed
    assert f"{datasets['dagger']}: 3 episodes, 90 frames: a lerobot-dagger dataset" in printed
    assert f"wrote {out}: 5 episodes, 130 frames (round 0: 2, round 1: 2, round 2: 1)" in printed
    merged, demo, dagger = _frames(out), _frames(datasets["demo"]), _frames(datasets["dagger"])
    for key in ("observation.state", "observation.environment_state", "action"):  # a round trip of every value
        np.testing.assert_array_equal(np.stack(merged[key][:40]), np.stack(demo[key]))
        np.testing.assert_array_equal(np.stack(merged[key][40:]), np.stack(dagger[key]))
    np.testing.assert_array_equal(np.stack(merged["expert_action"][40:]), np.stack(dagger["expert_action"]))


def test_merge_command_refuses_bad_input_in_one_line(datasets, tmp_path, capsys):
    from lerobot_dagger.cli import main

    assert main(["merge", str(datasets["demo"]), str(tmp_path / "nothing"), "--out", str(tmp_path / "m")]) == 2
    assert "nothing is not a LeRobot dataset" in capsys.readouterr().err
    assert main(["merge", str(datasets["demo"]), "--rounds", "0", "1", "--out", str(tmp_path / "m")]) == 2
    assert "one entry per source" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_import_command_round_trip(datasets, capsys):
    from lerobot_dagger.cli import main

    out = datasets["base"] / "imported_cli"
    assert main(["import", str(datasets["roll"]), "--out", str(out), "--round", "2"]) == 0
    assert f"wrote {out}: 1 episodes, 20 frames (round 2: 1)" in capsys.readouterr().out
    src, imp = _frames(datasets["roll"]), _frames(out)
    np.testing.assert_array_equal(np.stack(imp["action"]), np.stack(src["action"]))
    iv = src["intervention"].to_numpy(bool)
    assert (imp["control_source"].to_numpy()[iv] == int(schema.ControlSource.HUMAN)).all()
    assert (imp["control_source"].to_numpy()[~iv] == int(schema.ControlSource.POLICY)).all()
    np.testing.assert_array_equal(np.stack(imp["expert_action"][iv]), np.stack(src["action"][iv]))
    assert main(["import", str(datasets["demo"]), "--out", str(datasets["base"] / "never")]) == 2
    assert "no 'intervention' feature" in capsys.readouterr().err
