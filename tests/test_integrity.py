"""Datasets that survive anything: one writer at a time, verify / repair, torn and truncated files, lost info.json,
validation before writing, exit codes. Real recorder datasets, real processes and real kills."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures import STATE_FEATURES, env_episodes, load_stock, record

from lerobot_dagger import cli
from lerobot_dagger.dataset_lock import DatasetLock, lock_path
from lerobot_dagger.integrity import EXIT_CORRUPT, EXIT_REPAIRABLE, DatasetCorruptError, verify
from lerobot_dagger.provenance import read_episode_table, read_sidecar_rows
from lerobot_dagger.recorder import DaggerRecorder, WriterOptions
from lerobot_dagger.recovery import recover

HELPER = Path(__file__).with_name("recorder_kill_helper.py")
SCENE = ["--scene.episode_length=12"]


@pytest.fixture(scope="module")
def frames():
    return env_episodes(3)


def _dataset(root: Path, frames, n: int = 3) -> Path:
    with DaggerRecorder.create(root, repo_id="local/t", fps=50, features=STATE_FEATURES, task="cube") as rec:
        for i in range(n):
            record(rec, frames[i], round=0, strategy="bc", seed=i, success=True)
    return root


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _meta_file(root: Path, episode: int) -> Path:
    import pyarrow.parquet as pq

    return next(p for p in sorted((root / "meta/episodes").rglob("*.parquet"))
                if episode in pq.read_table(p, columns=["episode_index"])["episode_index"].to_pylist())


def _data_file(root: Path, episode: int) -> Path:
    import pyarrow.parquet as pq

    row = pq.read_table(_meta_file(root, episode)).to_pylist()[0]
    return root / f"data/chunk-{row['data/chunk_index']:03d}/file-{row['data/file_index']:03d}.parquet"


def _torn_uncommitted_episode(root: Path, frames) -> None:
    """The state a SIGKILL during an append can leave: the next episode's files written, its meta file without a
    footer, the sidecar (commit point) not yet replaced, info.json already counting it."""
    sidecar = (root / "meta/dagger_episodes.parquet").read_bytes()
    with DaggerRecorder.open(root) as rec:
        record(rec, frames[0], round=1, strategy="bc", seed=9)
    (root / "meta/dagger_episodes.parquet").write_bytes(sidecar)
    meta = _meta_file(root, 3)
    meta.write_bytes(meta.read_bytes()[: meta.stat().st_size // 2])


# ------------------------------------------------------------------------------------------- one writer at a time
def test_a_second_writer_command_is_refused_with_exit_2(tmp_path, frames, capsys):
    """(The refusal while a real second process writes, and the takeover of a dead holder's lock:
    `test_recorder.test_sigkill_keeps_saved_episodes`.)"""
    root = _dataset(tmp_path / "ds", frames, n=1)
    before = _tree(root)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom lerobot_dagger.dataset_lock import DatasetLock\n"
        f"DatasetLock({str(root)!r}, command='another writer').acquire()\nprint('locked', flush=True)\n"
        "time.sleep(120)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        for argv in (["record-demos", f"--root={root}", "--episodes=1", *SCENE], ["repair", str(root)]):
            assert cli.main(argv) == 2
            err = capsys.readouterr().err
            assert f"PID {holder.pid}: another writer" in err and "Traceback" not in err
    finally:
        holder.kill()
        holder.wait()
    assert _tree(root) == before


def test_the_lock_is_reentrant_in_one_process_and_released_on_close(tmp_path, frames):
    root = tmp_path / "ds"
    with DatasetLock(root) as outer:
        _dataset(root, frames, n=1)  # the recorder takes the same lock again inside
        assert outer.path == lock_path(root) and outer.path.exists()
    fd = os.open(lock_path(root), os.O_RDWR)
    try:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free again
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------- torn / truncated files
def test_a_torn_meta_file_is_repaired_by_writers_and_pointed_to_repair_by_readers(tmp_path, frames, capsys):
    root = _dataset(tmp_path / "ds", frames)
    _torn_uncommitted_episode(root, frames)
    rep = verify(root)
    assert rep.exit_code == EXIT_REPAIRABLE and len(rep.rows) == 3
    assert any(p.startswith("meta/episodes/") for p in rep.uncommitted)

    assert cli.main(["info", str(root)]) == 2
    assert "lerobot-dagger repair" in capsys.readouterr().err
    assert cli.main(["viz", str(root), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "lerobot-dagger repair" in capsys.readouterr().err
    assert cli.main(["verify", str(root)]) == EXIT_REPAIRABLE
    capsys.readouterr()

    # A writing command rolls the torn episode back and appends.
    assert cli.main(["record-demos", f"--root={root}", "--episodes=1", "--round=1", *SCENE]) == 0
    table = read_episode_table(root)
    assert table["dagger_round"].tolist() == [0, 0, 0, 1] and verify(root).ok
    assert load_stock(root).num_episodes == 4


def test_a_truncated_committed_data_file_is_found_refused_and_dropped_only_when_asked(tmp_path, frames, capsys):
    root = _dataset(tmp_path / "ds", frames)
    lengths = read_episode_table(root)["length"].tolist()
    data = _data_file(root, 1)
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    rep = verify(root)
    assert rep.exit_code == EXIT_CORRUPT and rep.corrupt_episodes == [1]
    assert cli.main(["verify", str(root)]) == EXIT_CORRUPT
    assert "--drop-corrupt" in capsys.readouterr().out

    before = _tree(root)
    assert cli.main(["collect", f"--root={root}", "--strategy.type=bc", "--episodes=1", *SCENE]) == 2
    err = capsys.readouterr().err
    assert "CORRUPT" in err and "repair" in err and "Traceback" not in err
    assert cli.main(["repair", str(root)]) == EXIT_CORRUPT  # committed data is never dropped unasked
    assert _tree(root) == before
    with pytest.raises(DatasetCorruptError):
        recover(root)

    assert cli.main(["repair", str(root), "--drop-corrupt"]) == 0
    assert "dropped corrupt episodes [1]" in capsys.readouterr().out
    assert verify(root).ok
    table = read_episode_table(root)
    assert table["seed"].tolist() == [0, 2] and table["length"].tolist() == [lengths[0], lengths[2]]
    ds = load_stock(root)
    assert ds.num_episodes == 2 and len(ds) == lengths[0] + lengths[2]
    last = ds[len(ds) - 1]
    assert int(last["episode_index"]) == 1 and int(last["index"]) == len(ds) - 1
    np.testing.assert_allclose(last["action"].numpy(), frames[2][-1]["action"], rtol=0, atol=0)


def test_a_deleted_info_json_is_restored_by_repair_with_correct_totals(tmp_path, frames, capsys):
    root = _dataset(tmp_path / "ds", frames)
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").unlink()
    assert verify(root).exit_code == EXIT_REPAIRABLE
    assert cli.main(["info", str(root)]) == 2
    assert f"lerobot-dagger repair {root}" in capsys.readouterr().err
    assert cli.main(["repair", str(root)]) == 0
    restored = json.loads((root / "meta/info.json").read_text())
    for key in ("total_episodes", "total_frames", "total_tasks", "features", "fps", "splits"):
        assert restored[key] == info[key], key
    assert restored["total_tasks"] == 1
    ds = load_stock(root)
    assert ds[len(ds) - 1]["task"] == "cube"


def test_every_committed_episode_is_durable_before_its_commit(tmp_path, frames, monkeypatch):
    """fsync of the episode's data, meta, info and stats files (and their folders) before the sidecar's replace."""
    import lerobot_dagger.recorder as recorder_mod

    synced, commits = [], []
    real_fsync, real_write_sidecar = recorder_mod.fsync_paths, recorder_mod.write_sidecar
    monkeypatch.setattr(recorder_mod, "fsync_paths", lambda ps: (synced.append(list(ps)), real_fsync(ps)))
    monkeypatch.setattr(recorder_mod, "write_sidecar",
                        lambda root, rows, durable=False: (commits.append((len(synced), durable)),
                                                           real_write_sidecar(root, rows, durable=durable)))
    root = _dataset(tmp_path / "ds", frames, n=2)
    assert commits[1:] == [(1, True), (2, True)]  # create's empty sidecar, then one commit per episode
    for ep, paths in enumerate(synced):
        names = {str(Path(p).relative_to(root)) for p in paths}
        assert {str(_data_file(root, ep).relative_to(root)), str(_meta_file(root, ep).relative_to(root)),
                "meta/info.json", "meta/stats.json", "data/chunk-000", "meta"} <= names


# ------------------------------------------------------------------------------------------ exit codes, Ctrl-C
def test_ctrl_c_exits_130_saying_how_many_episodes_were_saved(tmp_path):
    """A real process: SIGINT during record-demos with two env processes stops cleanly (no traceback, no deadlock
    in the process pool), exit 130, says how many episodes were saved, and leaves a consistent dataset. (User
    errors: exit 2, one line, `test_commands`.)"""
    root = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-m", "lerobot_dagger.cli", "record-demos", f"--root={root}",
                             "--episodes=200", "--scene.episode_length=40", "--collection.num_envs=2"],
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # not ignored, as in a
    # shell's background jobs
    deadline = time.time() + 120
    while time.time() < deadline and not (root / "meta/dagger_episodes.parquet").exists():
        time.sleep(0.2)
    while time.time() < deadline and len(read_sidecar_rows(root)) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "episodes of round 0 saved" in err and "Traceback" not in err
    assert verify(root).ok
    saved = len(read_episode_table(root))
    assert f"({saved} in all)" in err and 2 <= saved < 200


def test_frames_that_fail_validation_never_reach_the_dataset(tmp_path, frames):
    """Property test of the recorder's frame validator: random shapes, dtypes, NaN / inf, missing and extra keys
    are refused naming the key, and the episode buffer is unchanged."""
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    from lerobot_dagger.errors import FrameValidationError

    good = frames[0][0]
    keys = sorted(good)
    rec = DaggerRecorder.create(tmp_path / "ds", repo_id="local/t", fps=50, features=STATE_FEATURES, task="cube",
                                writer=WriterOptions(background=False))
    rec.add_frame(good)

    @hypothesis.settings(max_examples=150, deadline=None, database=None)
    @hypothesis.given(key=st.sampled_from(keys), change=st.sampled_from(["shape", "dtype", "nan", "inf", "missing",
                                                                          "extra"]),
                      size=st.integers(0, 20))
    def check(key, change, size):
        f = dict(good)
        v = np.asarray(good[key])
        if change == "shape":
            hypothesis.assume(size != v.size)
            f[key] = np.zeros(size, dtype=v.dtype)
        elif change == "dtype":
            f[key] = v.astype(np.complex64)
        elif change in ("nan", "inf"):
            # NaN means "absent" in the DAgger columns (no proposal, no label); observations and actions must be finite
            hypothesis.assume(key.startswith("observation.") or key == "action")
            w = v.copy()
            w.flat[size % v.size] = np.nan if change == "nan" else np.inf
            f[key] = w
        elif change == "missing":
            del f[key]
        else:
            key = f"observation.extra_{size}"
            f[key] = np.zeros(3, dtype=np.float32)
        with pytest.raises(FrameValidationError, match=key.replace(".", r"\.")):
            rec.add_frame(f)
        assert rec.num_buffered_frames == 1

    check()
    rec.discard_episode()
    rec.close()
    assert read_episode_table(tmp_path / "ds").empty
