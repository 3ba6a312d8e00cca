"""DaggerRecorder on real LeRobotDataset v3 files: round trip, append, validation, crash safety, LeRobot's edit
tools."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures import STATE_FEATURES as FEATS
from fixtures import env_episodes, expert_window_frames, record
from fixtures import load_stock as load

from lerobot_dagger import schema
from lerobot_dagger.dataset_lock import DatasetLockedError
from lerobot_dagger.errors import DatasetMismatchError, FrameValidationError
from lerobot_dagger.provenance import EpisodeMeta, episode_counts, read_episode_table
from lerobot_dagger.recorder import DaggerRecorder, WriterOptions
from lerobot_dagger.recovery import recover, repair

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def env_frames():
    """Two short episodes of real env frames (30 steps each, expert in control for steps 10..19)."""
    return env_episodes(2)


def test_create_append_roundtrip(tmp_path, env_frames):
    root = tmp_path / "ds"
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=FEATS, task="cube") as rec:
        assert record(rec, env_frames[0], round=0, strategy="demo", seed=0, success=True) == 0
        record(rec, env_frames[1], round=0, strategy="demo", seed=1, success=False)
    with DaggerRecorder.open(root, features=FEATS, fps=50, robot_type="aloha") as rec:
        assert record(rec, env_frames[0], round=1, strategy="hg_dagger", strategy_params={"thr": 0.3}, seed=7) == 2

    ds = load(root)
    assert ds.num_episodes == 3 and len(ds) == 90
    item = ds[60 + 12]  # episode 2, frame 12: expert in control
    assert bool(item["intervention"]) and int(item["control_source"]) == 1 and int(item["dagger_round"]) == 1
    assert ds.meta.tasks.index.tolist() == ["cube"]
    item = ds[60 + 2]
    assert not bool(item["intervention"]) and bool(np.isnan(item["expert_action"].numpy()).all())
    np.testing.assert_allclose(ds[5]["observation.state"].numpy(), env_frames[0][5]["observation.state"], rtol=1e-6)

    t = read_episode_table(root)
    assert t["episode_index"].tolist() == [0, 1, 2]
    assert t["dagger_round"].tolist() == [0, 0, 1]
    assert t["strategy"].tolist() == ["demo", "demo", "hg_dagger"]
    assert json.loads(t["strategy_params"][2]) == {"thr": 0.3}
    assert t["success"].tolist()[:2] == [True, False] and t["success"].isna()[2]
    assert t["n_expert_labels"].tolist() == [10, 10, 10] and t["n_interventions"].tolist() == [1, 1, 1]
    assert t["n_context_switches"].tolist() == [2, 2, 2] and t["expert_steps"].tolist() == [10, 10, 10]


def test_append_mismatch_is_refused_before_writing(tmp_path, env_frames):
    root = tmp_path / "ds"
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=FEATS, task="cube") as rec:
        record(rec, env_frames[0])
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    other = {**FEATS, "observation.environment_state": {"dtype": "float32", "shape": (14,), "names": None}}
    with pytest.raises(DatasetMismatchError, match="observation.environment_state"):
        DaggerRecorder.open(root, features=other)
    with pytest.raises(DatasetMismatchError, match="fps 50 in the dataset, 30 requested"):
        DaggerRecorder.open(root, fps=30)
    with pytest.raises(DatasetMismatchError, match="robot_type"):
        DaggerRecorder.open(root, robot_type="koch")
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("action", np.zeros(13, np.float32), "'action': shape"),
        ("action", np.full(14, np.nan, np.float32), "'action': 14 NaN/inf"),
        ("observation.state", np.full(14, np.inf, np.float32), "'observation.state'.*NaN/inf"),
        ("executed_action", np.full(14, np.nan, np.float32), "'executed_action'"),
        ("gate_score", np.array([np.inf], np.float32), "'gate_score': 1 inf"),
        ("intervention", np.array([1]), "'intervention': dtype int64, expected bool"),
        ("control_source", np.array([0.5]), "'control_source': dtype float64"),
        ("control_source", np.array([7]), "'control_source': value 7 is not a ControlSource"),
        ("observation.state", "oops", "'observation.state'"),
    ],
)
def test_bad_frames_are_rejected_naming_the_key(tmp_path, env_frames, key, value, match):
    with DaggerRecorder.create(tmp_path / "ds", repo_id="local/t", fps=50, features=FEATS,
                               writer=WriterOptions(background=False)) as rec:
        rec.add_frame(env_frames[0][0])
        with pytest.raises(FrameValidationError, match=match):
            rec.add_frame({**env_frames[0][1], key: value})
        assert rec.num_buffered_frames == 1  # the bad frame was not buffered
        rec.discard_episode()
    assert load(tmp_path / "ds").num_episodes == 0 if (tmp_path / "ds/meta/episodes").exists() else True


def test_nan_allowed_where_the_schema_says_and_missing_keys(tmp_path, env_frames):
    with DaggerRecorder.create(tmp_path / "ds", repo_id="local/t", fps=50, features=FEATS,
                               writer=WriterOptions(background=False)) as rec:
        f = {**env_frames[0][0], "gate_score": np.array([np.nan], np.float32), "policy_action": np.full(14, np.nan)}
        rec.add_frame(f)  # NaN gate score / policy action are "absent", float64 is cast
        bad = dict(f)
        del bad["segment"]
        with pytest.raises(FrameValidationError, match=r"missing \['segment'\]"):
            rec.add_frame(bad)
        with pytest.raises(FrameValidationError, match=r"unexpected \['foo'\]"):
            rec.add_frame({**f, "foo": 1})


def test_episode_counts_are_derived_and_checked(tmp_path, env_frames):
    iv = np.array([0, 1, 1, 0, 1, 0], bool)
    cs = np.array([0, 2, 2, 0, 3, 0])
    el = np.array([0, 1, 1, 1, 1, 0], bool)
    assert episode_counts(iv, cs, el) == {
        "n_expert_labels": 4,
        "n_interventions": 2,
        "n_intervention_steps": 3,
        "n_context_switches": 4,
        "expert_steps": 3,
    }
    with DaggerRecorder.create(tmp_path / "ds", repo_id="local/t", fps=50, features=FEATS,
                               writer=WriterOptions(background=False)) as rec:
        for f in env_frames[0]:
            rec.add_frame(f)
        with pytest.raises(ValueError, match="n_interventions=3 but the frames give 1"):
            rec.save_episode(EpisodeMeta(n_interventions=3))
        assert rec.num_buffered_frames == 30  # kept: fix the meta and retry
        rec.save_episode(EpisodeMeta(n_interventions=1))
    assert read_episode_table(tmp_path / "ds")["n_interventions"].tolist() == [1]


def test_lerobot_edit_tools_work_on_recorded_and_resumed_dataset(tmp_path, env_frames):
    from lerobot.datasets.dataset_tools import delete_episodes, split_dataset

    root = tmp_path / "ds"
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=FEATS, task="cube") as rec:
        record(rec, env_frames[0])
        record(rec, env_frames[1])
    with DaggerRecorder.open(root) as rec:
        record(rec, env_frames[0], round=1)
    ds = load(root)
    d = delete_episodes(ds, [1], output_dir=tmp_path / "del", repo_id="local/del")
    assert d.num_episodes == 2 and len(d) == 60 and int(d[45]["dagger_round"]) == 1
    s = split_dataset(ds, {"a": [0], "b": [1, 2]}, output_dir=tmp_path / "split")
    assert s["b"].num_episodes == 2 and bool(np.isnan(s["b"][0]["gate_score"]))


def test_video_cameras_roundtrip(tmp_path):
    feats = {**schema.observation_features(7, {"top": (48, 64)}), **schema.dagger_features()}
    rng = np.random.default_rng(0)
    root = tmp_path / "vid"
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=feats, task="cube") as rec:
        for _ in range(2):
            for _t in range(6):
                rec.add_frame(
                    {
                        "observation.state": rng.standard_normal(14),
                        "observation.environment_state": rng.standard_normal(7),
                        "observation.images.top": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                        "action": rng.standard_normal(14),
                        "intervention": False,
                        "control_source": 0,
                        "expert_labeled": False,
                        "policy_action": rng.standard_normal(14),
                        "expert_action": np.full(14, np.nan),
                        "executed_action": rng.standard_normal(14),
                        "gate_score": 0.1,
                        "segment": 0,
                    }
                )
            rec.save_episode()
    ds = load(root)
    assert ds.num_episodes == 2 and ds[8]["observation.images.top"].shape == (3, 48, 64)


def test_recover_rolls_back_an_uncommitted_episode(tmp_path, env_frames):
    """A save that died between LeRobot's writes and the sidecar commit (the sidecar lists fewer episodes)."""
    import shutil

    root = tmp_path / "ds"
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=FEATS, task="cube") as rec:
        record(rec, env_frames[0])
        rec.flush()
        shutil.copy(root / "meta/dagger_episodes.parquet", tmp_path / "sidecar_1")
        record(rec, env_frames[1])
    shutil.copy(tmp_path / "sidecar_1", root / "meta/dagger_episodes.parquet")  # episode 1 "not committed"
    (root / "meta/info.json").write_text("{ torn")  # and info.json torn mid-write
    report = recover(root)
    assert report["rolled_back_episodes"] == [1]
    ds = load(root)
    assert ds.num_episodes == 1 and len(ds) == 30
    with DaggerRecorder.open(root) as rec:
        record(rec, env_frames[1], round=2)
    assert read_episode_table(root)["dagger_round"].tolist() == [0, 2] and load(root).num_episodes == 2


@pytest.mark.parametrize("mode", ["mid_episode", "mid_save"])
def test_sigkill_keeps_saved_episodes(tmp_path, mode):
    from lerobot.datasets import LeRobotDataset

    from lerobot_dagger.envs import make_env

    root = tmp_path / "kill"
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "recorder_kill_helper.py"), str(root), "2", mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONPATH": str(HERE)},
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("READY 2"), line
        # While it writes, a second writer is refused at once, naming its PID; nothing is written by the refusal
        # (compared where the holder itself writes nothing meanwhile: mid_save's episode is still being written).
        before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
        with pytest.raises(DatasetLockedError, match=rf"PID {proc.pid}.*recorder_kill_helper"):
            DaggerRecorder.open(root)
        with pytest.raises(DatasetLockedError):
            repair(root)
        if mode == "mid_episode":
            assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with DaggerRecorder.open(root, features=FEATS, fps=50) as rec:  # the dead holder's lock is taken over; recovers
        n = rec._next_episode
        assert n in ((2, 3) if mode == "mid_save" else (2,))
        for f in expert_window_frames(make_env("transfer_cube"), 5):
            rec.add_frame(f)
        rec.save_episode(EpisodeMeta(round=2))
    ds = LeRobotDataset("local/kill", root=root, video_backend="pyav")
    assert ds.num_episodes == n + 1 and len(ds) == 30 * (n + 1)
    t = read_episode_table(root)
    assert t["dagger_round"].tolist() == [1] * n + [2] and t["seed"].tolist()[:2] == [0, 1]
    assert not (root / "images").exists()


def _same_parquet(a: Path, b: Path, drop=()) -> None:
    import pyarrow.parquet as pq

    ta, tb = pq.read_table(a), pq.read_table(b)
    ta, tb = ta.drop([c for c in drop if c in ta.column_names]), tb.drop([c for c in drop if c in tb.column_names])
    assert ta.schema.equals(tb.schema, check_metadata=True), a
    # NaN-aware, bit-exact value comparison (json spells floats with repr, NaN as NaN, keeps -0.0)
    assert json.dumps(ta.to_pylist()) == json.dumps(tb.to_pylist()), a


def test_direct_writer_writes_what_lerobot_writes(tmp_path, env_frames):
    """The recorder's own writer (default for numeric features) and LeRobot's `save_episode` give the same files."""
    eps = [list(env_frames[0]), list(env_frames[1]), list(env_frames[0])]
    eps[1][5] = {**eps[1][5], "task": "other"}  # a second task
    st = eps[2][3]["observation.state"].copy()
    st[0] = -0.0
    eps[2][3] = {**eps[2][3], "observation.state": st}
    roots = {}
    for direct in (True, False):
        root = roots[direct] = tmp_path / f"direct_{direct}"
        with DaggerRecorder.create(
            root, repo_id="local/t", fps=50, features=FEATS, task="cube", writer=WriterOptions(direct_writer=direct)
        ) as rec:
            record(rec, eps[0])
            record(rec, eps[1])
        # resumed: new files, running stats
        with DaggerRecorder.open(root, writer=WriterOptions(direct_writer=direct)) as rec:
            record(rec, eps[2], round=1)
    a, b = roots[True], roots[False]
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len([f for f in files if f.parts[0] == "data"]) == 3
    for rel in files:
        if rel.suffix == ".parquet":
            _same_parquet(a / rel, b / rel, drop=("recorded_at",))
        elif rel.name != "dagger_info.json":  # the recorder's own backup (totals only refreshed by LeRobot's path)
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel  # info.json, stats.json: same bytes
    assert load(a).num_episodes == 3


def test_episode_stats_equal_lerobot_compute_episode_stats():
    from lerobot.datasets.compute_stats import compute_episode_stats

    from lerobot_dagger.lerobot_compat.stats import episode_stats

    for seed in range(12):
        rng = np.random.default_rng(seed)
        n = [2, 3, 57, 400, 1001][seed % 5]
        data, feats = {}, {}
        x = (rng.standard_normal((n, 14)) * 10 ** rng.uniform(-6, 4)).astype(np.float32)
        x[:, 2] = 0.25  # a constant dimension next to varying ones
        if seed % 3 == 0:
            x = np.round(x, 2)  # ties, -0.0
        if seed % 2 == 0:
            x[rng.random((n, 14)) < 0.3] = np.nan
            x[:, 5] = np.nan
        for k, v in {
            "vec": x,
            "vec2": x[:, :7].copy() * 3,
            "sc": x[:, 0].copy(),
            "flag": rng.random(n) < 0.3,
            "int": np.cumsum(rng.integers(0, 3, n)),
            "const": np.full(n, 7),
            "timestamp": np.arange(n) / 50,
        }.items():
            data[k] = v
            feats[k] = {
                "dtype": {"b": "bool", "i": "int64"}.get(v.dtype.kind, "float32"),
                "shape": (v.shape[1],) if v.ndim == 2 else (1,),
            }
        ref, got = compute_episode_stats(data, feats), episode_stats(data, feats)
        assert list(ref) == list(got)
        for f in ref:
            assert list(ref[f]) == list(got[f])
            for s in ref[f]:
                r, g = np.asarray(ref[f][s]), np.asarray(got[f][s])
                assert r.dtype == g.dtype and r.shape == g.shape, (seed, f, s)
                assert np.array_equal(r, g, equal_nan=True) and np.array_equal(np.signbit(r), np.signbit(g)), (
                    seed,
                    f,
                    s,
                )
