"""The per-episode table: sidecar round trip, derivation from frames, round summaries and selection; checkpoints."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from fixtures import env_episodes, resumed_dataset

from lerobot_dagger import provenance
from lerobot_dagger.checkpoints import checkpoint_hash, resolve_checkpoint
from lerobot_dagger.errors import CheckpointNotFoundError
from lerobot_dagger.provenance import (
    derive_episode_table,
    episodes_for_rounds,
    episodes_up_to_round,
    read_episode_table,
    round_table,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return resumed_dataset(tmp_path_factory.mktemp("prov") / "dagger", env_episodes(2))


def test_round_table_and_selection(dataset):
    t = read_episode_table(dataset)
    r = round_table(t)
    assert r["dagger_round"].tolist() == [1, 2]
    assert r["episodes"].tolist() == [2, 1] and r["frames"].tolist() == [60, 30]
    assert r["expert_labels"].tolist() == [20, 10] and r["interventions"].tolist() == [2, 1]
    assert r["success_rate"].tolist() == [0.5, 1.0]
    assert episodes_up_to_round(t, 1) == [0, 1] and episodes_for_rounds(t, [2]) == [2]
    assert list(round_table(t.iloc[:0]).columns) == provenance.ROUND_COLUMNS


def test_derived_table_agrees_with_the_sidecar_where_the_frames_know(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    (copy / provenance.SIDECAR).unlink()
    with pytest.warns(UserWarning, match="deriving the episode table"):
        derived = read_episode_table(copy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recorded = read_episode_table(dataset)
    known = ["episode_index", "dagger_round", "length", *provenance.COUNT_FIELDS, "task"]
    pd.testing.assert_frame_equal(derived[known], recorded[known])
    assert derived["seed"].isna().all() and derived["source"].unique().tolist() == ["derived"]
    assert derive_episode_table(copy, dagger_round=7)["dagger_round"].tolist() == [7, 7, 7]


def test_episode_counts_and_missing_values():
    iv = np.array([0, 1, 1, 0, 1, 0], bool)
    cs = np.array([0, 1, 1, 0, 2, 0])
    assert provenance.episode_counts(iv, cs, iv) == {
        "n_expert_labels": 3, "n_interventions": 2, "n_intervention_steps": 3, "n_context_switches": 4,
        "expert_steps": 3}
    assert all(provenance.isna(v) for v in (None, float("nan"), pd.NA, np.float32("nan")))
    assert not any(provenance.isna(v) for v in (0, "", False, np.zeros(3), np.full(2, np.nan), [None]))


def test_sidecar_round_trip_keeps_types(tmp_path):
    meta = provenance.EpisodeMeta(round=2, strategy="hg_dagger", strategy_params={"beta": np.float32(0.5)}, seed=3,
                                  success=None, **dict.fromkeys(provenance.COUNT_FIELDS, 1))
    rows = [provenance.sidecar_row(0, 30, "cube", meta)]
    provenance.write_sidecar(tmp_path, rows)
    back = provenance.read_sidecar_rows(tmp_path)
    assert back[0]["success"] is None and back[0]["seed"] == 3 and back[0]["strategy_params"] == '{"beta": 0.5}'
    table = provenance.sidecar_frame(back)
    assert str(table["seed"].dtype) == "Int64" and str(table["success"].dtype) == "boolean"


def test_checkpoint_hash_and_resolution(tmp_path):
    (tmp_path / "pretrained_model").mkdir()
    (tmp_path / "pretrained_model/model.safetensors").write_bytes(b"abc")
    h = checkpoint_hash(tmp_path)
    assert h == "sha256:ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert checkpoint_hash(tmp_path / "pretrained_model/model.safetensors") == h
    with pytest.raises(CheckpointNotFoundError, match="config.json"):
        resolve_checkpoint(tmp_path)  # weights without a config are no checkpoint
    (tmp_path / "pretrained_model/config.json").write_text("{}")
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints/last").symlink_to(tmp_path, target_is_directory=True)
    for path in (tmp_path, tmp_path / "pretrained_model", run):
        assert resolve_checkpoint(path) == (tmp_path / "pretrained_model").resolve()
    with pytest.raises(CheckpointNotFoundError, match="no model.safetensors"):
        checkpoint_hash(tmp_path / "nothing")
