"""Writing episodes the way LeRobot 0.6.1's `DatasetWriter.save_episode` does, faster, and what the recorder
patches in LeRobot's writer.

* `DirectWriter`: for datasets without image / video features, the same data / meta-episodes parquet files
  (schema, metadata, values) and the same `info.json` / `stats.json` bytes as `save_episode` followed by
  `rotate_files`, without a HF `Dataset` per episode; `info.json` / `stats.json` are replaced atomically.
* `rotate_files`: close LeRobot's writers after an episode so that the next one starts new files (the layout
  `LeRobotDataset.resume` produces), which makes every saved episode complete on disk.
* `install_fast_embed_images`: skip LeRobot's per-row `embed_images` map for tables without image columns.
* `json_indent4`: LeRobot's `write_json` layout, byte for byte, ~10x faster.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_dagger.lerobot_compat.stats import episode_stats
from lerobot_dagger.provenance import atomic_write_bytes


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    from lerobot.datasets.utils import update_chunk_file_indices

    return update_chunk_file_indices(int(chunk), int(file), int(chunks_size))


class DirectWriter:
    """Writes one episode's data file, meta-episodes file, tasks, `info.json` and `stats.json` exactly as LeRobot
    0.6.1's `DatasetWriter.save_episode` followed by `rotate_files` does for a dataset without image / video
    features (same files, schemas, parquet options, values and stats), without building a HF `Dataset` per episode
    or looking up the task of every frame. Keeps `ds.meta` (info, tasks, stats) current, as LeRobot does.
    """

    def __init__(self, ds):
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        self.ds = ds
        m = ds.meta
        self.features = m.features
        self.hf_features = get_hf_features_from_features(m.features)
        self.arrow_schema = self.hf_features.arrow_schema
        self.last = None  # the previous episode's file indices and end frame
        if m.episodes is not None and len(m.episodes) > 0:
            e = m.episodes[-1]
            self.last = {k: int(e[k]) for k in ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
                                                "meta/episodes/file_index", "dataset_to_index")}

    def write(self, ep: int, n: int, cols: dict[str, np.ndarray], tasks: list[str] | None, default_task: str) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, INFO_PATH, STATS_PATH, flatten_dict, serialize_dict

        m = self.ds.meta
        root = Path(m.root)
        episode_tasks = list({default_task}) if tasks is None else list(set(tasks))
        m.save_episode_tasks(episode_tasks)  # writes meta/tasks.parquet when a task is new
        if tasks is None or len(episode_tasks) == 1:
            task_index = np.full(n, int(m.get_task_index(episode_tasks[0])), dtype=np.int64)
        else:
            lut = {t: int(m.get_task_index(t)) for t in episode_tasks}
            task_index = np.array([lut[t] for t in tasks], dtype=np.int64)
        start = 0 if self.last is None else self.last["dataset_to_index"]
        # The episode buffer as LeRobot holds it before writing: shape-(1,) features as (N,) columns.
        buf = {}
        for key, ft in self.features.items():
            if key == "timestamp":
                buf[key] = np.arange(n) / m.fps  # float64, as np.stack of Python floats
            elif key == "frame_index":
                buf[key] = np.arange(n, dtype=np.int64)
            elif key == "episode_index":
                buf[key] = np.full(n, ep, dtype=np.int64)
            elif key == "index":
                buf[key] = np.arange(start, start + n, dtype=np.int64)
            elif key == "task_index":
                buf[key] = task_index
            else:
                a = cols[key]
                buf[key] = a.reshape(n) if tuple(ft["shape"]) == (1,) else a
        ep_stats = episode_stats(buf, self.features)

        if self.last is None:
            d_chunk, d_file, m_chunk, m_file = 0, 0, 0, 0
        else:
            d_chunk, d_file = _next_file(self.last["data/chunk_index"], self.last["data/file_index"], m.chunks_size)
            m_chunk, m_file = _next_file(self.last["meta/episodes/chunk_index"], self.last["meta/episodes/file_index"],
                                         m.chunks_size)
        # Data file (the arrow table HF `Dataset.from_dict(..., features=hf_features)` builds).
        arrays = []
        for field in self.arrow_schema:
            a = buf[field.name]
            if pa.types.is_fixed_size_list(field.type):
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(a).reshape(-1),
                                                                         type=field.type.value_type), type=field.type))
            else:
                arrays.append(pa.array(a, type=field.type))
        table = pa.Table.from_arrays(arrays, schema=self.arrow_schema)
        path = root / m.data_path.format(chunk_index=d_chunk, file_index=d_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True) as w:
            w.write_table(table)
        # Meta-episodes file: the row `DatasetMetadata.save_episode` buffers, flushed by `_close_writer`.
        row = {"episode_index": ep, "tasks": episode_tasks, "length": n, "data/chunk_index": d_chunk,
               "data/file_index": d_file, "dataset_from_index": start, "dataset_to_index": start + n,
               **flatten_dict({"stats": ep_stats}),
               "meta/episodes/chunk_index": m_chunk, "meta/episodes/file_index": m_file}
        mtable = pa.Table.from_pydict({k: [v.tolist() if isinstance(v, np.ndarray) else v] for k, v in row.items()})
        mpath = root / DEFAULT_EPISODES_PATH.format(chunk_index=m_chunk, file_index=m_file)
        mpath.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(mpath, schema=mtable.schema, compression="snappy", use_dictionary=True) as w:
            w.write_table(mtable)
        # info.json / stats.json (`DatasetMetadata.save_episode`).
        m.info.total_episodes += 1
        m.info.total_frames += n
        m.info.total_tasks = len(m.tasks)
        m.info.splits = {"train": f"0:{m.info.total_episodes}"}
        # Same bytes as `write_info` / `write_stats`, but replaced atomically (never torn; no info backup needed).
        atomic_write_bytes(root / INFO_PATH, json_indent4(m.info.to_dict()).encode())
        m.stats = aggregate_stats([m.stats, ep_stats]) if m.stats is not None else ep_stats
        atomic_write_bytes(root / STATS_PATH, json_indent4(serialize_dict(m.stats)).encode())
        self.last = {"data/chunk_index": d_chunk, "data/file_index": d_file, "meta/episodes/chunk_index": m_chunk,
                     "meta/episodes/file_index": m_file, "dataset_to_index": start + n}


# ---------------------------------------------------------------------------------------------------------------
# LeRobot 0.6.1 internals used by the writer
# ---------------------------------------------------------------------------------------------------------------


def install_fast_embed_images() -> None:
    """Skip LeRobot's per-row `embed_images` map for tables without image columns (~1 s of a 1.2 s save).

    `embed_table_storage` is a no-op for tables without Image/Audio/Video features, so skipping the row-wise
    `datasets.map` is behaviour-preserving; tables with images still go through the original.
    """
    import datasets
    import lerobot.datasets.dataset_writer as dw

    if getattr(dw.embed_images, "_dagger_fast", False):
        return
    original = dw.embed_images

    def embed_images(dataset):
        if not any(isinstance(f, datasets.Image) for f in dataset.features.values()):
            return dataset
        return original(dataset)

    embed_images._dagger_fast = True
    dw.embed_images = embed_images


def rotate_files(ds) -> None:
    """Close the data / meta-episodes parquet writers and make the next episode start new files.

    After this the last episode is complete on disk (parquet footers written, meta row flushed), and the next
    `save_episode` behaves exactly as the first one after `LeRobotDataset.resume`: new data, meta-episodes and video
    files. (`meta.episodes` is only read for `[-1]` by the 0.6.1 writer in that state, so a one-row stand-in
    avoids reloading the episodes table after every episode.)
    """
    w, m = ds.writer, ds.meta
    w.close_writer()
    m._close_writer()  # flushes the metadata buffer, writes the footer
    last = {k: (v[0] if isinstance(v, list) else v) for k, v in m.latest_episode.items() if not k.startswith("stats/")}
    m.episodes = [last]
    m.latest_episode = None
    w._latest_episode = None




def last_episode_files(ds, direct: DirectWriter | None) -> list[Path]:
    """The files the last saved episode wrote or changed (data, meta-episodes, videos, info / stats / tasks), for
    fsync before its commit. `direct`: the `DirectWriter` that wrote it, else LeRobot's writer did (`rotate_files`
    left its meta row in `ds.meta.episodes[-1]`)."""
    from lerobot.datasets.utils import DEFAULT_EPISODES_PATH

    m, root = ds.meta, Path(ds.meta.root)
    last = direct.last if direct is not None else m.episodes[-1]
    files = [root / m.data_path.format(chunk_index=last["data/chunk_index"], file_index=last["data/file_index"]),
             root / DEFAULT_EPISODES_PATH.format(chunk_index=last["meta/episodes/chunk_index"],
                                                 file_index=last["meta/episodes/file_index"])]
    files += [root / m.video_path.format(video_key=k, chunk_index=last[f"videos/{k}/chunk_index"],
                                         file_index=last[f"videos/{k}/file_index"]) for k in m.video_keys]
    files += [p for p in (root / "meta/info.json", root / "meta/stats.json", root / "meta/tasks.parquet") if p.exists()]
    return files


def json_indent4(obj) -> str:
    """`json.dumps(obj, indent=4, ensure_ascii=False)`, byte for byte, for dicts (str keys) / lists / str / int /
    float / bool / None: what LeRobot's `write_json` writes, without the pure-Python indenting encoder (~10x faster
    on stats.json's long float lists). Anything else goes to `json.dumps` itself."""
    from json.encoder import encode_basestring as enc_str

    inf = float("inf")

    def fl(o: float) -> str:
        if o != o:
            return "NaN"
        if o == inf:
            return "Infinity"
        if o == -inf:
            return "-Infinity"
        return float.__repr__(o)

    out: list[str] = []
    app = out.append

    def enc(o, level: int) -> None:
        if isinstance(o, str):
            app(enc_str(o))
        elif o is None:
            app("null")
        elif o is True:
            app("true")
        elif o is False:
            app("false")
        elif isinstance(o, int):
            app(int.__repr__(o))
        elif isinstance(o, float):
            app(fl(o))
        elif isinstance(o, (list, tuple)):
            if not o:
                app("[]")
                return
            ind = "\n" + "    " * (level + 1)
            try:
                app("[" + ind + ("," + ind).join(map(fl, o)) + "\n" + "    " * level + "]")  # all floats
                return
            except TypeError:
                pass
            app("[")
            for i, x in enumerate(o):
                app("," + ind if i else ind)
                enc(x, level + 1)
            app("\n" + "    " * level + "]")
        elif isinstance(o, dict):
            if not o:
                app("{}")
                return
            ind = "\n" + "    " * (level + 1)
            app("{")
            for i, (k, v) in enumerate(o.items()):
                if type(k) is not str:
                    raise _NotFastError
                app(("," + ind if i else ind) + enc_str(k) + ": ")
                enc(v, level + 1)
            app("\n" + "    " * level + "}")
        else:
            raise _NotFastError

    try:
        enc(obj, 0)
    except (_NotFastError, RecursionError):
        return json.dumps(obj, indent=4, ensure_ascii=False)
    return "".join(out)


class _NotFastError(Exception):
    pass



