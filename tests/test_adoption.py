"""Datasets the plugin did not write (`adoption`): stock LeRobot datasets, a state one and one in the hub's aloha
layout (top camera 480×640 as video + state, `next.done`, robot type unset), take rounds in place; their original
frames stay bit-identical, stock LeRobot loads and trains on the result; what the scenes cannot extend is refused
and left untouched; an interrupted backfill is finished or rolled back."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from fixtures import MOTORS, foreign_dataset, tiny_act, tiny_run_config

from lerobot_dagger import adoption, dataset_tools, schema
from lerobot_dagger.commands import (
    CollectConfig,
    EvalConfig,
    RecordDemosConfig,
    collect,
    evaluate_checkpoint,
    record_demos,
)
from lerobot_dagger.config import CollectionSettings, EvalSettings, SceneSettings
from lerobot_dagger.errors import DatasetMismatchError
from lerobot_dagger.integrity import verify
from lerobot_dagger.provenance import read_episode_table
from lerobot_dagger.recovery import recover
from lerobot_dagger.strategies import HGDAggerConfig

BIN = Path(sys.executable).parent


def snapshot(root: Path) -> dict:
    """Every original value: each data file's columns (arrow tables) and each video file's bytes (hash)."""
    tables = {p.relative_to(root): pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))}
    videos = {p.relative_to(root): hashlib.sha256(p.read_bytes()).hexdigest() for p in (root / "videos").rglob("*")
              if p.is_file()}
    return {"tables": tables, "videos": videos}


def assert_originals_unchanged(root: Path, before: dict) -> None:
    for rel, table in before["tables"].items():
        after = pq.read_table(root / rel)
        for name in table.column_names:
            old, new = table.column(name), after.column(name)
            assert new.slice(0, len(old)).equals(old), f"{rel}: column {name} changed"
    for rel, digest in before["videos"].items():
        assert hashlib.sha256((root / rel).read_bytes()).hexdigest() == digest, f"{rel} changed"


def tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def load(root: Path):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}", root=root, video_backend="pyav")


# ---------------------------------------------------------------------------------------------------- state


def test_record_demos_into_a_stock_state_dataset_keeps_every_original_value(tmp_path):
    root = foreign_dataset(tmp_path / "stock")
    before = snapshot(root)
    counts = record_demos(RecordDemosConfig(root=root, scene=SceneSettings(episode_length=20), episodes=1,
                                            collection=CollectionSettings(post_success_steps=0)))
    assert counts["episodes"] == 3  # round 0: the 2 imported episodes and the new demonstration
    assert_originals_unchanged(root, before)
    assert verify(root).ok
    table = read_episode_table(root)
    assert table["source"].tolist()[:2] == ["dataset:local/stock/0", "dataset:local/stock/1"]
    assert table["strategy"].tolist() == ["imported", "imported", "bc"]
    ds = load(root)
    assert ds.num_episodes == 3 and ds.meta.features["action"]["names"] == MOTORS
    old, new = ds[0], ds[len(ds) - 1]
    assert int(old["control_source"]) == int(schema.ControlSource.DATASET) and not bool(old["expert_labeled"])
    assert np.isnan(old["expert_action"].numpy()).all()  # no label of the plugin's expert is claimed
    assert table["n_expert_labels"].tolist()[:2] == [0, 0] and table["expert_steps"].tolist()[:2] == [0, 0]
    np.testing.assert_array_equal(old["executed_action"].numpy(), old["action"].numpy())
    assert int(new["control_source"]) == int(schema.ControlSource.EXPERT) and bool(new["next.done"])
    assert not bool(ds[len(ds) - 2]["next.done"])
    # Merged with a plugin dataset that lacks `next.done`: it is filled in there (True on each last frame).
    plugin = tmp_path / "plugin"
    record_demos(RecordDemosConfig(root=plugin, scene=SceneSettings(episode_length=20), episodes=2,
                                   collection=CollectionSettings(post_success_steps=0)))
    merged = dataset_tools.aggregate([root, plugin], tmp_path / "merged", repo_id="local/merged")
    frames = pd.concat(pd.read_parquet(f) for f in sorted((merged / "data").rglob("*.parquet")))
    last = frames.groupby("episode_index")["frame_index"].transform("max") == frames["frame_index"]
    np.testing.assert_array_equal(frames["next.done"].to_numpy(bool), last.to_numpy())
    assert load(merged).num_episodes == 5


@pytest.mark.parametrize("kind", ["fps", "camera", "state"])
def test_what_the_scenes_cannot_extend_is_refused_and_left_unchanged(tmp_path, kind):
    root = {"fps": lambda p: foreign_dataset(p, fps=30, n_eps=1, length=4),
            "camera": lambda p: foreign_dataset(p, cameras={"cam_high": (24, 32)}, env_state=False, n_eps=1, length=4),
            "state": lambda p: foreign_dataset(p, state_dim=7, n_eps=1, length=4)}[kind](tmp_path / kind)
    digest = tree_hash(root)
    want = {"fps": "fps 30", "camera": "cam_high", "state": r"observation.state of size \(7,\)"}[kind]
    with pytest.raises(DatasetMismatchError, match=want):
        record_demos(RecordDemosConfig(root=root, scene=SceneSettings(episode_length=10), episodes=1))
    assert tree_hash(root) == digest


def test_an_interrupted_backfill_is_finished_by_the_next_writer(tmp_path, monkeypatch):
    root = foreign_dataset(tmp_path / "stock", n_eps=2)
    before = snapshot(root)
    real_replace, calls = os.replace, []

    def dying_replace(src, dst):  # the process "dies" after the commit, with one staged file renamed over
        if str(src).endswith(adoption.STAGED_SUFFIX):
            calls.append(src)
            if len(calls) == 2:
                raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(adoption.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        adoption.adopt(root)
    monkeypatch.setattr(adoption.os, "replace", real_replace)
    assert (root / adoption.JOURNAL).exists()
    report = recover(root)
    assert report["adoption_finished"] and not (root / adoption.JOURNAL).exists()
    assert verify(root).ok and not list(root.rglob(f"*{adoption.STAGED_SUFFIX}"))
    assert_originals_unchanged(root, before)
    assert load(root).meta.features[schema.CONTROL_SOURCE]["dtype"] == "int64"


def test_a_backfill_interrupted_before_its_commit_leaves_the_originals(tmp_path):
    root = foreign_dataset(tmp_path / "stock", n_eps=1, length=4)
    digest = tree_hash(root)
    stray = next((root / "data").rglob("*.parquet"))
    (stray.parent / (stray.name + adoption.STAGED_SUFFIX)).write_bytes(b"torn")
    assert adoption.finish_adoption(root) == [str(stray.relative_to(root)) + adoption.STAGED_SUFFIX]
    assert tree_hash(root) == digest


# ---------------------------------------------------------------------------------------------------- camera


def test_a_hub_style_camera_dataset_takes_a_round_and_stock_lerobot_trains_on_it(tmp_path, capfd):
    """Top camera 480×640 (video) + state, as the hub's aloha sets: a policy trained on it collects an HG-DAgger
    round into it, and stock `lerobot-train` trains on the result."""
    from lerobot_dagger.config import TrainSettings
    from lerobot_dagger.training import train_policy

    root = foreign_dataset(tmp_path / "hub", cameras={"top": (480, 640)}, env_state=False, n_eps=2, length=8)
    before = snapshot(root)
    capfd.readouterr()  # what stock LeRobot printed while the test built its dataset
    scene = adoption.dataset_scene(adoption.read_info(root), SceneSettings())
    assert (scene.obs_type, scene.cameras, scene.observation_height, scene.observation_width) == (
        "pixels_agent_pos", ["top"], 480, 640)
    adoption.adopt(root)
    policy = tiny_act(chunk_size=5, n_action_steps=5)
    ckpt = train_policy(root, policy=policy, output_dir=tmp_path / "train", repo_id="local/hub", seed=0,
                        settings=TrainSettings(steps=2, batch_size=2, log_freq=1)).checkpoint_dir
    counts = collect(CollectConfig(root=root, checkpoint=str(ckpt), episodes=1, strategy=HGDAggerConfig(),
                                   scene=SceneSettings(episode_length=12),
                                   collection=CollectionSettings(post_success_steps=0)))
    assert counts["round"] == 1 and counts["episodes"] == 1
    assert_originals_unchanged(root, before)
    assert verify(root).ok
    ds = load(root)
    assert ds.num_episodes == 3 and ds[len(ds) - 1]["observation.images.top"].shape == (3, 480, 640)
    # `eval` shows the camera policy its camera without being told (the scene's default is state observations).
    result = evaluate_checkpoint(EvalConfig(checkpoint=str(ckpt), scene=SceneSettings(episode_length=4),
                                            eval=EvalSettings(episodes=1)))
    assert result["n_eval_episodes"] == 1
    # The plugin picks a working video backend quietly: torchcodec, which cannot load here (no FFmpeg shared
    # libraries), would otherwise print its multi-line load error each time a video dataset is opened.
    printed = capfd.readouterr()
    assert "torchcodec" not in printed.err + printed.out and "Traceback" not in printed.err
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [str(BIN / "lerobot-train"), "--dataset.repo_id=local/hub", f"--dataset.root={root}", "--policy.type=act",
         "--policy.dim_model=32", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
         "--policy.dim_feedforward=64", "--policy.chunk_size=5", "--policy.n_action_steps=5",
         "--policy.pretrained_backbone_weights=null", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--batch_size=2", "--steps=2", "--num_workers=0", "--wandb.enable=false", "--save_checkpoint=false",
         "--dataset.video_backend=pyav", f"--output_dir={tmp_path / 'stock_train'}"],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "End of training" in out.stdout + out.stderr


def test_the_loop_starts_from_a_foreign_dataset_and_leaves_it_unchanged(tmp_path):
    from lerobot_dagger.loop import read_progress, run

    src = foreign_dataset(tmp_path / "stock", n_eps=2, length=12)
    digest = tree_hash(src)
    out = run(tiny_run_config(tmp_path / "run", initial_dataset=src, episodes_per_round=1, eval_episodes=1))
    assert tree_hash(src) == digest
    table = read_episode_table(out / "dataset")
    assert table["dagger_round"].tolist() == [0, 0, 1]
    assert table["strategy"].tolist()[:2] == ["imported", "imported"]
    assert read_progress(out)["completed_rounds"] == [0, 1]
    assert verify(out / "dataset").ok


def test_imported_frames_are_training_targets_of_the_label_modes(tmp_path):
    """No expert label is claimed for them, yet "labels" / "weighted" training samples them as any demonstration."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.config import TrainingViewConfig
    from lerobot_dagger.training_view import TrainingView

    root = foreign_dataset(tmp_path / "stock", n_eps=2, length=8)
    adoption.adopt(root)
    ds = LeRobotDataset("local/stock", root=root, delta_timestamps={"action": [i / 50 for i in range(5)]},
                        video_backend="pyav")
    for mode in ("labels", "weighted"):
        view = TrainingView(ds, TrainingViewConfig(mode=mode))
        assert (view.frame_weights() > 0).all()
        assert not view[0]["action_is_pad"].any() and view[7]["action_is_pad"].tolist() == [False] + [True] * 4
