"""`DaggerRecorder`: write DAgger episodes into a LeRobotDataset v3 that stock LeRobot tools open.

Usage (the collection loop)::

    features = {**observation_features(7), **dagger_features()}
    with DaggerRecorder.create(root, repo_id="local/cube_r1", fps=50, features=features,
                               task="Transfer the cube") as rec:
        for ep in range(n):
            for t in range(T):
                rec.add_frame({**observation_to_frame(obs, features), "action": label, "intervention": ...})
            rec.save_episode(EpisodeMeta(round=1, strategy="hg_dagger", seed=ep, success=ok,
                                         checkpoint_path=ckpt, checkpoint_hash=checkpoint_hash(ckpt)))
        # close() (the `with` exit) waits for every queued episode and finalizes the dataset.

Contracts
---------
* `add_frame` validates synchronously (exact key set, shape, dtype, finiteness, enum ranges) and raises
  `FrameValidationError` naming the key; the frame is then *not* buffered and the episode buffer is kept, so the
  caller may `discard_episode()` or fix and continue. Frames are copied: the caller may reuse its arrays.
* `save_episode(meta)` hands the buffered episode to a background writer thread (``background=True``, the
  default) and returns at once; the episode is **durable when `flush()` (or `close()`) returns**. With
  ``background=False`` it is durable when `save_episode` returns. Writer errors are re-raised by the next call.
* Per-episode counts (expert labels, interventions, context switches, expert steps) are derived from the frames
  by `episode_counts` (pure); values given in `EpisodeMeta` must agree or `save_episode` raises.
* Crash safety (SIGKILL at any point): every episode is written to its *own* data / meta-episodes / video files,
  closed (parquet footer written) before it is committed; the commit point is the atomic replace of the sidecar
  table `meta/dagger_episodes.parquet`. `DaggerRecorder.open` (`recovery.recover`) rolls a dataset back to its last
  committed episode: files of an uncommitted episode are deleted, `info.json` / `stats.json` are rebuilt. The
  partial in-memory episode is simply lost. With ``durable=True`` (the default) an episode's files and folders are
  fsync'ed before the commit and the sidecar's replace after it, so a committed episode also survives a power loss.
* One writer at a time: `create` / `open` take the dataset's writer lock (`dataset_lock`), held until `close`; a
  second writer is refused at once with the holder's PID and command. A dataset with corrupt committed episodes
  (`integrity.verify`) is refused, pointing to `lerobot-dagger repair`.
* Every resume in LeRobot 0.6.1 starts new files anyway; writing one file set per episode is the same layout
  that `resume()` after every episode would produce, and LeRobot's readers, `delete_episodes` and
  `split_dataset` work on it (tested).
* Speed: `add_frame` copies each frame straight into preallocated per-episode columns (no per-frame dicts, no
  LeRobot `add_frame`; `episode_buffer`). For datasets without image / video features the episode files are written
  by `lerobot_compat.writer.DirectWriter` (`direct_writer`, default there): the same files and bytes as LeRobot's
  `save_episode` (tested against it), with vectorised episode stats. Camera datasets go through LeRobot's writer
  (PNG staging, video encoding).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import queue
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.dataset_lock import DatasetLock
from lerobot_dagger.episode_buffer import EpisodeBuffer
from lerobot_dagger.errors import DaggerError, DatasetMismatchError
from lerobot_dagger.lerobot_compat.writer import (
    DirectWriter,
    install_fast_embed_images,
    last_episode_files,
    rotate_files,
)
from lerobot_dagger.provenance import (
    SIDECAR,
    EpisodeMeta,
    derive_episode_table,
    episode_counts,
    fsync_paths,
    read_info,
    read_sidecar_rows,
    repo_id_of,
    sidecar_row,
    write_info_backup,
    write_sidecar,
)
from lerobot_dagger.recovery import recover
from lerobot_dagger.validation import LEROBOT_DEFAULT_KEYS, FrameValidator, check_dagger_features, feature_mismatches

logger = logging.getLogger(__name__)

#: GIL switch interval (s) while the background writer works (`sys.setswitchinterval`; restored after each episode).
WRITER_SWITCH_INTERVAL = 0.0005


@dataclass(frozen=True)
class WriterOptions:
    """How a recorder writes its episodes.

    Attributes:
        background: save episodes in a writer thread (durable at `flush()`), else synchronously.
        queue_size: episodes that may wait for the writer before `save_episode` blocks (bounds memory).
        vcodec: video codec for camera streams (LeRobot's default "libsvtav1" when None; e.g. "h264").
        image_writer_threads: LeRobot's PNG staging threads for camera datasets (0: in the writer thread).
        direct_writer: write episodes with `lerobot_compat.writer.DirectWriter` (same files and values as LeRobot's
            `save_episode`, ~20x faster) instead of LeRobot's; None = whenever there are no image / video features
            (the only case it supports).
        durable: fsync each episode's files before its commit (power-loss safe; its cost is in
            `benchmarks/recorder.py`). Off, a committed episode survives a killed process but not a power loss.
    """

    background: bool = True
    queue_size: int = 2
    vcodec: str | None = None
    image_writer_threads: int = 0
    direct_writer: bool | None = None
    durable: bool = True

    def lerobot_kwargs(self) -> dict:
        """Keyword arguments of `LeRobotDataset.create` / `resume` for these options."""
        kwargs = {"image_writer_threads": self.image_writer_threads, "batch_encoding_size": 1, "video_backend": "pyav"}
        if self.vcodec:
            from lerobot.configs import RGBEncoderConfig

            kwargs["rgb_encoder"] = RGBEncoderConfig(vcodec=self.vcodec)
        return kwargs


@contextlib.contextmanager
def _locked(root: Path):
    """The writer lock of `root`, released again unless the recorder built under it takes it over (keeps it)."""
    lock = DatasetLock(root).acquire()
    try:
        yield lock
    except BaseException:
        lock.release()
        raise


class RecorderStateError(DaggerError, RuntimeError):
    """The recorder was used out of order (e.g. `add_frame` after `close`, `save_episode` with no frames)."""


class DaggerRecorder:
    """Records DAgger episodes into a LeRobotDataset v3 (see the module docstring for the contracts).

    Build with `DaggerRecorder.create(...)` (new dataset) or `DaggerRecorder.open(...)` (append); use as a context
    manager or call `close()`.
    """

    def __init__(self, ds, *, task: str, writer: WriterOptions, lock: DatasetLock):
        self._ds = ds
        self._lock = lock
        self._durable = writer.durable
        self.root = Path(ds.root)
        self.repo_id = ds.repo_id
        self.fps = int(ds.meta.fps)
        self.features = {k: v for k, v in ds.meta.features.items() if k not in LEROBOT_DEFAULT_KEYS}
        self.task = task
        self._buf = EpisodeBuffer(FrameValidator(self.features))
        numeric = not any(f["dtype"] in ("image", "video") for f in self.features.values())
        if writer.direct_writer and not numeric:
            raise ValueError("direct_writer=True needs a dataset without image / video features")
        direct = numeric if writer.direct_writer is None else writer.direct_writer
        self._direct = DirectWriter(ds) if direct else None
        self._rows = read_sidecar_rows(self.root) or []
        self._next_episode = int(ds.meta.total_episodes)
        self._closed = False
        self._error: BaseException | None = None
        self._background = writer.background
        self._queue: queue.Queue = queue.Queue(maxsize=writer.queue_size)
        self._thread = None
        if writer.background:
            self._thread = threading.Thread(target=self._worker, name="dagger-recorder", daemon=True)
            self._thread.start()

    # -- construction ------------------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        root: str | Path,
        *,
        repo_id: str,
        fps: int,
        features: dict[str, dict],
        robot_type: str = "aloha",
        task: str = "",
        use_videos: bool = True,
        writer: WriterOptions = WriterOptions(),
    ) -> DaggerRecorder:
        """Create a new dataset at `root` (must not exist).

        Args:
            features: LeRobot feature specs: observations + `schema.dagger_features()` (action included).
            fps: control frequency in Hz (timestamps are frame_index / fps).
            task: the default language instruction of every frame (a frame may override it with a "task" key).
            use_videos: camera features of dtype "video" are encoded to MP4; pass image features
                (`observation_features(..., use_videos=False)`) to store PNGs inside the parquet files instead.
            writer: how episodes are written (`WriterOptions`).
        """
        from lerobot.datasets import LeRobotDataset

        check_dagger_features(features)
        root = Path(root)
        with _locked(root) as lock:
            if root.exists():
                raise FileExistsError(f"{root} exists; use DaggerRecorder.open({str(root)!r}) to append to it")
            install_fast_embed_images()
            ds = LeRobotDataset.create(
                repo_id=repo_id, fps=fps, features=features, root=root, robot_type=robot_type, use_videos=use_videos,
                **writer.lerobot_kwargs(),
            )
            write_info_backup(root, repo_id)
            write_sidecar(root, [], durable=writer.durable)
            return cls(ds, task=task, writer=writer, lock=lock)

    @classmethod
    def open(
        cls,
        root: str | Path,
        *,
        features: dict[str, dict] | None = None,
        fps: int | None = None,
        robot_type: str | None = None,
        task: str | None = None,
        writer: WriterOptions = WriterOptions(),
    ) -> DaggerRecorder:
        """Open an existing dataset to append episodes (LeRobot `resume`).

        `task` defaults to the dataset's most recently added task. The requested `features` / `fps` /
        `robot_type` (when given) are compared with the dataset's first; any
        difference raises `DatasetMismatchError` listing all of them, before anything is written. The dataset is
        then rolled back to its last committed episode (`recovery.recover`, which refuses corrupt committed
        episodes), e.g. after a crash. Raises `DatasetLockedError` while another process writes to it.
        """
        root = Path(root)
        with _locked(root) as lock:
            return cls._open_locked(root, features, fps, robot_type, task, writer, lock)

    @classmethod
    def _open_locked(cls, root, features, fps, robot_type, task, writer, lock) -> DaggerRecorder:
        from lerobot.datasets import LeRobotDataset

        info = read_info(root)
        diffs = []
        if fps is not None and int(info["fps"]) != int(fps):
            diffs.append(f"fps {info['fps']} in the dataset, {fps} requested")
        if robot_type is not None and info.get("robot_type") != robot_type:
            diffs.append(f"robot_type {info.get('robot_type')!r} in the dataset, {robot_type!r} requested")
        if features is not None:
            diffs += feature_mismatches(features, info["features"])
        if diffs:
            raise DatasetMismatchError(f"cannot append to {root}: " + "; ".join(diffs))
        check_dagger_features(info["features"])
        if not (root / SIDECAR).exists():
            # A DAgger-featured dataset written by other tools: adopt its episodes as committed.
            write_sidecar(root, derive_episode_table(root, source="adopted").to_dict("records"))
        recover(root)
        install_fast_embed_images()
        ds = LeRobotDataset.resume(repo_id_of(root), root=root, **writer.lerobot_kwargs())
        if task is None:
            task = str(ds.meta.tasks.index[-1]) if ds.meta.tasks is not None and len(ds.meta.tasks) else ""
        return cls(ds, task=task, writer=writer, lock=lock)

    # -- frames ------------------------------------------------------------------------------------------------

    def add_frame(self, frame: dict) -> None:
        """Validate and buffer one frame (observation keys, `action`, DAgger keys; optional `task`, `dagger_round`).

        Raises `FrameValidationError` (naming the key) without buffering the frame.
        """
        self._check_open()
        self._buf.add(frame)

    @property
    def committed_episodes(self) -> int:
        """Episodes of the dataset that are committed (durable), this recorder's included."""
        return len(self._rows)

    @property
    def num_buffered_frames(self) -> int:
        """Frames of the current (unsaved) episode."""
        return self._buf.n

    def discard_episode(self) -> None:
        """Drop the buffered frames of the current episode (nothing of it was written)."""
        self._buf.reset()

    def save_episode(self, meta: EpisodeMeta | None = None, *, wait: bool = False) -> int:
        """Queue the buffered episode for writing and return its episode index.

        Durable when it returns if `wait=True` or the recorder is synchronous (`background=False`), otherwise when
        `flush()` / `close()` returns. Counts in `meta` are derived from the frames (`episode_counts`); a count given
        that differs raises `ValueError`. `dagger_round` frames are filled from `meta.round` (or must equal it).
        """
        self._check_open()
        if not self._buf.n:
            raise RecorderStateError("save_episode() with no buffered frames")
        meta = dataclasses.replace(meta or EpisodeMeta())
        taken = self._buf.take()
        n, cols, images, tasks, rounds = taken
        try:
            counts = episode_counts(cols[schema.INTERVENTION], cols[schema.CONTROL_SOURCE], cols[schema.EXPERT_LABELED])
            for k, v in counts.items():
                given = getattr(meta, k)
                if given is not None and int(given) != v:
                    raise ValueError(f"EpisodeMeta.{k}={given} but the frames give {v}; leave it None to derive it")
                setattr(meta, k, v)
            for i, r in sorted(rounds.items()):
                if r != int(meta.round):
                    raise ValueError(f"frame {i}: dagger_round={r} but EpisodeMeta.round={meta.round}")
        except ValueError:
            self._buf.restore(*taken)  # keep the episode: the caller may fix the meta and retry
            raise
        cols[schema.DAGGER_ROUND] = np.full((n, 1), int(meta.round), dtype=np.int64)
        if schema.NEXT_DONE in self.features:  # LeRobot's sim datasets carry it: True on the last frame
            cols[schema.NEXT_DONE] = (np.arange(n) == n - 1).reshape(n, 1)
        task_list = [tasks.get(i, self.task) for i in range(n)] if tasks else None
        ep = self._next_episode
        self._next_episode += 1
        item = (ep, n, cols, images, task_list, meta)
        if self._background:
            self._queue.put(item)
            if wait:
                self.flush()
        else:
            self._write_episode(*item)
        return ep

    # -- writer ------------------------------------------------------------------------------------------------

    def _worker(self) -> None:
        while True:
            item = self._queue.get()
            old_interval = sys.getswitchinterval()
            try:
                if item is None:
                    return
                if self._error is None:  # after a failure, later episodes are not written (they'd be misnumbered)
                    # While the writer holds the GIL, the loop thread waits up to the switch interval (5 ms by default)
                    # each time it comes back from GIL-free simulation code; a short interval bounds those stalls.
                    sys.setswitchinterval(min(old_interval, WRITER_SWITCH_INTERVAL))
                    self._write_episode(*item)
            except BaseException as e:  # noqa: BLE001  (re-raised in the caller's thread)
                logger.exception("Writing an episode failed")
                self._error = e
            finally:
                sys.setswitchinterval(old_interval)
                self._queue.task_done()

    def _write_episode(self, ep: int, n: int, cols: dict, images: dict, tasks: list[str] | None,
                       meta: EpisodeMeta) -> None:
        ds = self._ds
        if ds.meta.total_episodes != ep:
            raise DaggerError(f"internal: writing episode {ep} but the dataset has {ds.meta.total_episodes}")
        if self._direct is not None:
            self._direct.write(ep, n, cols, tasks, self.task)  # info.json written atomically: no backup needed
        else:  # image / video features: LeRobot's own writer (PNG staging, video encoding)
            for i in range(n):
                f = {k: a[i] for k, a in cols.items()}
                for k, frames in images.items():
                    f[k] = frames[i]
                f["task"] = tasks[i] if tasks is not None else self.task
                ds.add_frame(f)
            ds.save_episode()
            rotate_files(ds)
            write_info_backup(self.root, self.repo_id)  # LeRobot writes info.json in place
        names = {self.task} if tasks is None else set(tasks)
        row = sidecar_row(ep, n, names.pop() if len(names) == 1 else json.dumps(sorted(names)), meta)
        if self._durable:
            files = last_episode_files(ds, self._direct)
            fsync_paths([*files, *{p.parent for p in files}])
        self._rows.append(row)
        write_sidecar(self.root, self._rows, durable=self._durable)  # the commit point

    def _raise_pending_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise DaggerError(
                f"writing a queued episode failed: {err!r}; later queued episodes were not written"
            ) from err

    def flush(self) -> None:
        """Block until every queued episode is durable; re-raise a writer error."""
        if self._background and self._thread is not None:
            self._queue.join()
        self._raise_pending_error()

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderStateError("the recorder is closed")
        self._raise_pending_error()

    # -- lifecycle ---------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Write every queued episode, finalize the dataset; drops (and logs) an unsaved partial episode."""
        if self._closed:
            return
        self._closed = True
        if self._buf.n:
            logger.warning("close(): discarding %d frames of an unsaved episode", self._buf.n)
            self._buf.reset()
        try:
            if self._thread is not None:
                self._queue.put(None)
                self._thread.join()
        finally:
            try:
                self._ds.finalize()
                self._ds.meta.episodes = None  # drop the one-row stand-in (see lerobot_compat.writer.rotate_files)
            finally:
                self._lock.release()
        self._raise_pending_error()

    def __enter__(self) -> DaggerRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
