"""Logging DAgger episodes to rerun: who acted, what the policy proposed, what the expert said, and the gate.

One entity layout, one blueprint (`build_blueprint`) and one frame logger (`EpisodeLogger.log_frame`), shared by
the dataset replay (`lerobot_dagger.dataset_view.visualize`) and `LiveView(app_id, save_path, spawn)`, which logs
frames as the collection / DAgger loop records them; so an episode looks the same offline as it did live.

Entity layout (all scalars are float64 in rerun; joint values in the dataset's units, i.e. rad / gripper units):

| entity                           | archetype     | per frame | meaning                                            |
|----------------------------------|---------------|-----------|----------------------------------------------------|
| `camera/<cam>`                   | Image         | yes       | HWC uint8 camera image                             |
| `joints/<joint>/state`           | Scalars       | yes       | `observation.state[j]`                             |
| `joints/<joint>/executed`        | Scalars       | yes       | `executed_action[j]` (what was sent to the robot)  |
| `joints/<joint>/policy`          | Scalars       | if finite | `policy_action[j]` (learner's proposal)            |
| `joints/<joint>/expert`          | Scalars       | if finite | `expert_action[j]` (expert label)                  |
| `environment_state`              | Scalars (k,)  | yes       | `observation.environment_state`, if recorded       |
| `control/intervention`           | Scalars       | yes       | 1 where the expert / human was in control, else 0  |
| `control/source/<source>`        | Scalars       | while on  | thick bar at y=2 while `<source>` acts (segments)  |
| `control/expert_labeled`         | Scalars       | while on  | bar at y=2.5 where `action` is an expert label     |
| `control/segment/<segment>`      | Scalars       | while on  | bar at y=3 during recovery / correction segments   |
| `control/success`                | Scalars       | last      | marker at y=3.5 on the episode's last frame        |
| `gate/score`                     | Scalars       | if finite | the strategy's gate signal                         |
| `gate/threshold/<param>`         | Scalars       | yes       | horizontal line per numeric threshold-like param   |
| `meta/episode`                   | TextDocument  | per ep.   | episode / round metadata (markdown)                |
| `events`                         | TextLog       | on change | handovers, episode start / end                     |

Bars ("shaded segments") are thick lines that exist only while their condition holds; a `rr.Clear` on the
first frame after a segment ends breaks the line (rerun's scalar plots treat clears as holes). Policy / expert
series use the same trick, so a NaN proposal (no learner ran, expert not asked) shows as a gap, not as a line
interpolated across it.

Timelines: `frame_index` (frame within the episode, from 0), `index` (frame across the whole recording:
LeRobot's global `index` offline, a running counter live) and `timestamp` (`frame_index / fps`, seconds).
A single-episode replay shows `frame_index`; a round replay and the live view show `index`, where episodes
follow each other and the metadata panel shows the episode under the time cursor.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_dagger.errors import ConfigError
from lerobot_dagger.schema import (
    CONTROL_SOURCE,
    EXECUTED_ACTION,
    EXPERT_ACTION,
    EXPERT_LABELED,
    GATE_SCORE,
    INTERVENTION,
    MOTOR_NAMES,
    POLICY_ACTION,
    SEGMENT,
    ControlSource,
    Segment,
)

logger = logging.getLogger(__name__)

#: Key prefix of camera images in a frame / dataset (`observation.images.<cam>`).
IMAGES_PREFIX = f"{OBS_IMAGES}."

# Entity paths (the contract between the logger and the blueprint; tests read them back).
CAMERA = "camera"
JOINTS = "joints"
ENV_STATE = "environment_state"
CONTROL = "control"
GATE = "gate"
META = "meta/episode"
EVENTS = "events"
TIMELINE_FRAME = "frame_index"
TIMELINE_INDEX = "index"
TIMELINE_TIME = "timestamp"

#: Per-joint overlaid series: name → (frame key, RGB colour, line width).
JOINT_SERIES = {
    "state": (OBS_STATE, (150, 150, 150), 1.0),
    "executed": (EXECUTED_ACTION, (20, 20, 20), 2.0),
    "policy": (POLICY_ACTION, (31, 119, 180), 1.5),
    "expert": (EXPERT_ACTION, (255, 127, 14), 1.5),
}
SOURCE_COLORS = {
    ControlSource.POLICY: (31, 119, 180),
    ControlSource.EXPERT: (255, 127, 14),
    ControlSource.HUMAN: (214, 39, 40),
    ControlSource.BETA_EXPERT: (188, 189, 34),
    ControlSource.DATASET: (127, 127, 127),
    ControlSource.CORRECTED: (23, 190, 207),
}
SEGMENT_COLORS = {Segment.RECOVERY: (148, 103, 189), Segment.CORRECTION: (140, 86, 75)}
# y levels of the bars in the control view (intervention itself is a 0/1 line below them).
Y_SOURCE, Y_LABELED, Y_SEGMENT, Y_SUCCESS = 2.0, 2.5, 3.0, 3.5
BAR_WIDTH = 8.0

_THRESHOLD_NAME = re.compile(r"thresh|thr$|^thr_|(^|_)tau(_|$)|^tau", re.IGNORECASE)


# --------------------------------------------------------------------------------------------------------------
# Helpers


def _scalar(value: Any, default: float = math.nan) -> float:
    """First element of a scalar / (1,) array / tensor as a Python float (`default` if absent)."""
    if value is None:
        return default
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    return float(arr[0]) if arr.size else default


def _vector(value: Any) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(-1)


def _source_name(source: int) -> str:
    try:
        return ControlSource(source).name.lower()
    except ValueError:
        return f"source_{source}"


def threshold_params(params: Mapping[str, Any] | None) -> dict[str, float]:
    """The numeric entries of a strategy's params dict whose name looks like a gate threshold.

    "Looks like a threshold": contains `thresh`, or is / starts with `tau` (`tau_sup`, `tau_auto`), or is
    `thr` / `thr_*`. Booleans and non-finite values are skipped. Nested dicts are flattened with `.`.
    """
    out: dict[str, float] = {}
    for key, value in (params or {}).items():
        if isinstance(value, Mapping):
            out.update({f"{key}.{k}": v for k, v in threshold_params(value).items()})
        elif (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
              and _THRESHOLD_NAME.search(str(key)) and math.isfinite(float(value))):
            out[str(key)] = float(value)
    return out


def has_display() -> bool:
    """Whether a native viewer window can be opened here (macOS / Windows, or an X11 / Wayland display)."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# --------------------------------------------------------------------------------------------------------------
# Blueprint


def build_blueprint(
    cameras: Sequence[str],
    motor_names: Sequence[str] = MOTOR_NAMES,
    *,
    env_state: bool = False,
    timeline: str = TIMELINE_FRAME,
    live: bool = False,
) -> rrb.Blueprint:
    """The layout of an episode view, readable at a glance.

    Left column: cameras, the episode metadata and the event log. Right column, top to bottom: the control
    timeline (who acted, interventions, expert labels, segments, success), the gate signal with its thresholds,
    and one plot per joint (left arm on the first grid row, right arm on the second) overlaying state, executed
    action, policy proposal and expert label (a second tab holds the environment state, if recorded).

    Args:
        cameras: camera names (entity `camera/<name>`).
        motor_names: joint names, one plot each.
        env_state: add the environment-state tab.
        timeline: the time panel's timeline (`frame_index` for one episode, `index` for several / live).
        live: follow the newest data and show the last 10 s (500 frames at 50 fps) in the control / gate plots.
    """
    left = [rrb.Spatial2DView(origin=f"{CAMERA}/{cam}", name=cam) for cam in cameras]
    left += [rrb.TextDocumentView(origin=META, name="Episode"), rrb.TextLogView(origin=EVENTS, name="Events")]
    window = None
    if live:
        window = rrb.VisibleTimeRange(
            timeline,
            start=rrb.TimeRangeBoundary.cursor_relative(seq=-500),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    control = rrb.TimeSeriesView(
        origin=CONTROL,
        name="Control source / interventions",
        axis_y=rrb.ScalarAxis(range=(-0.25, Y_SUCCESS + 0.35), zoom_lock=True),
        time_ranges=window,
    )
    gate = rrb.TimeSeriesView(origin=GATE, name="Gate", time_ranges=window)
    n_cols = max(1, math.ceil(len(motor_names) / 2))
    joints = rrb.Grid(
        *[rrb.TimeSeriesView(origin=f"{JOINTS}/{name}", name=name) for name in motor_names],
        grid_columns=n_cols,
        name="Joints: state / executed / policy / expert",
    )
    bottom: rrb.Container | rrb.View = joints
    if env_state:
        bottom = rrb.Tabs(joints, rrb.TimeSeriesView(origin=ENV_STATE, name="Environment state"))
    right = rrb.Vertical(control, gate, bottom, row_shares=[1.2, 1.0, 3.0])
    left_col = rrb.Vertical(*left, row_shares=[2.0] * len(cameras) + [1.2, 1.0])
    return rrb.Blueprint(
        rrb.Horizontal(left_col, right, column_shares=[1.0, 2.2]),
        rrb.TimePanel(timeline=timeline),
        collapse_panels=False,
    )


# --------------------------------------------------------------------------------------------------------------
# The one frame logger


class EpisodeLogger:
    """Logs DAgger episodes frame by frame into a `rerun.RecordingStream`; shared by the replay and the live view.

    Call order per episode: `start_episode(meta)`, `log_frame(frame)` per frame, `end_episode(success)`.

    Args:
        rec: the recording stream to log into.
        motor_names: the names of the 14 joints (per-joint entities).
        fps: frames per second, for the `timestamp` timeline (None: no timestamp timeline).
        flush_every: send the buffered scalars every this many frames (None: only at `end_episode` / `flush`).
    """

    def __init__(self, rec: rr.RecordingStream, motor_names: Sequence[str] = MOTOR_NAMES, fps: float | None = None,
                 flush_every: int | None = None):
        self.rec = rec
        self.motor_names = list(motor_names)
        self.fps = fps
        self.flush_every = flush_every
        self.index = 0  # running global index (live); replays pass the dataset's own index
        self._styled: set[str] = set()
        # Scalars are buffered and sent as columns (`send_columns` per entity): a `rec.log` per scalar is too slow
        # for 50 Hz. path → rows of (frame_index, index, value); clears apart (a different archetype).
        self._rows: dict[str, list[tuple[int, int, float]]] = {}
        self._clears: dict[str, list[tuple[int, int]]] = {}
        self._unflushed = 0
        self._meta: dict[str, Any] = {}
        self._reset_episode()

    # ---- styling: static, once per entity, so both paths look identical
    def _style(self, path: str, make: Any) -> None:
        # `make` builds the archetype lazily: constructing one per frame is too slow.
        if path not in self._styled:
            self.rec.log(path, make(), static=True)
            self._styled.add(path)

    def _reset_episode(self) -> None:
        self.frame_index = 0
        self._thresholds: dict[str, float] = {}
        self._on: set[str] = set()  # entities with a value on the previous frame (to clear on the next)
        self._prev_source: int | None = None
        self._prev_intervention = False
        self._counts = {"frames": 0, "intervention_frames": 0, "interventions": 0, "expert_labels": 0, "handovers": 0}
        self._source_frames: dict[str, int] = {}

    def _set_time(self, frame_index: int, index: int) -> None:
        self.rec.set_time(TIMELINE_FRAME, sequence=frame_index)
        self.rec.set_time(TIMELINE_INDEX, sequence=index)
        if self.fps:
            self.rec.set_time(TIMELINE_TIME, duration=frame_index / self.fps)

    def _push(self, path: str, value: float) -> None:
        self._rows.setdefault(path, []).append((self.frame_index, self.index, float(value)))

    def _push_clear(self, path: str) -> None:
        self._clears.setdefault(path, []).append((self.frame_index, self.index))

    def _indexes(self, rows: Sequence[tuple]) -> list[rr.TimeColumn]:
        frames = np.array([r[0] for r in rows], dtype=np.int64)
        cols = [rr.TimeColumn(TIMELINE_FRAME, sequence=frames),
                rr.TimeColumn(TIMELINE_INDEX, sequence=np.array([r[1] for r in rows], dtype=np.int64))]
        if self.fps:
            cols.append(rr.TimeColumn(TIMELINE_TIME, duration=frames / float(self.fps)))
        return cols

    def flush(self) -> None:
        """Send the buffered scalar rows (one `send_columns` per entity). Called by `end_episode` and, with
        `flush_every=k`, every k frames; call it yourself before reading the stream mid-episode."""
        for path, rows in self._rows.items():
            if rows:
                self.rec.send_columns(path, indexes=self._indexes(rows),
                                      columns=rr.Scalars.columns(scalars=np.array([r[2] for r in rows])))
        for path, rows in self._clears.items():
            if rows:
                self.rec.send_columns(path, indexes=self._indexes(rows),
                                      columns=rr.Clear.columns(is_recursive=np.zeros(len(rows), dtype=bool)))
        self._rows, self._clears, self._unflushed = {}, {}, 0

    def _log_or_clear(self, path: str, value: float | None, on: set[str]) -> None:
        """Log `value` at `path`, or, where it is absent / NaN, clear the path once (breaks the plotted line)."""
        if value is not None and math.isfinite(value):
            self._push(path, value)
            on.add(path)
        elif path in self._on:
            self._push_clear(path)

    def _log_text(self, success: bool | None = None, final: bool = False) -> None:
        m = self._meta
        title = f"### Episode {m.get('episode_index', '?')}"
        if m.get("round") is not None:
            title += f" — round {m['round']}"
        rows = [("strategy", m.get("strategy"))]
        if final:
            outcome = "unknown" if success is None else ("**success**" if success else "**failure**")
            c = self._counts
            seconds = f" ({c['frames'] / self.fps:.2f} s)" if self.fps else ""
            rows += [
                ("outcome", outcome),
                ("frames", f"{c['frames']}{seconds}"),
                ("interventions", f"{c['interventions']} ({c['intervention_frames']} frames)"),
                ("expert labels", c["expert_labels"]),
                ("handovers", c["handovers"]),
                ("frames by source", ", ".join(f"{k}: {v}" for k, v in sorted(self._source_frames.items()))),
            ]
        skip = {"episode_index", "round", "strategy", "params", "success"}
        rows += [(k, v) for k, v in m.items() if k not in skip and v is not None and not isinstance(v, Mapping)]
        params = m.get("params")
        if isinstance(params, Mapping) and params:
            rows.append(("params", ", ".join(f"{k}={v}" for k, v in params.items())))
        if self._thresholds:
            rows.append(("gate thresholds", ", ".join(f"{k}={v:g}" for k, v in self._thresholds.items())))
        body = "\n".join(f"| {k} | {v} |" for k, v in rows if v is not None and v != "")
        text = f"{title}\n\n| | |\n|---|---|\n{body}\n"
        self.rec.log(META, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def _event(self, text: str, level: str = "INFO") -> None:
        self.rec.log(EVENTS, rr.TextLog(text, level=level))

    # ---- public API
    def start_episode(self, meta: Mapping[str, Any] | None = None, index: int | None = None) -> None:
        """Begin an episode.

        Args:
            meta: episode metadata, e.g. `{"episode_index": 3, "round": 2, "strategy": "hg_dagger",
                "params": {"threshold": 0.1}, "task": "..."}`. Numeric threshold-like params (see
                `threshold_params`) become horizontal lines on the gate plot.
            index: global index of the episode's first frame (None: continue the running counter).
        """
        self._reset_episode()
        self._meta = dict(meta or {})
        if index is not None:
            self.index = int(index)
        self._thresholds = threshold_params(self._meta.get("params"))
        self._set_time(0, self.index)
        self._log_text()
        info = [f"round {self._meta['round']}"] if self._meta.get("round") is not None else []
        info += [str(self._meta["strategy"])] if self._meta.get("strategy") else []
        details = f" ({', '.join(info)})" if info else ""
        self._event(f"episode {self._meta.get('episode_index', '?')} started{details}")

    def log_frame(self, frame: Mapping[str, Any], frame_index: int | None = None, index: int | None = None) -> None:
        """Log one frame (the dict the recorder gets) at `frame_index` within the episode / `index` overall.

        Args:
            frame: observation keys (`observation.state` (14,), `observation.environment_state` (k,),
                `observation.images.<cam>` (H, W, 3) uint8), `action` (14,) and the DAgger keys of
                `lerobot_dagger.schema` (`intervention`, `control_source`, ... each a scalar or (1,) array).
                Missing keys are skipped; NaN policy / expert / gate values are drawn as gaps.
            frame_index: frame within the episode (None: the next one).
            index: global frame index (None: the running counter).
        """
        if frame_index is not None:
            self.frame_index = int(frame_index)
        if index is not None:
            self.index = int(index)
        self._set_time(self.frame_index, self.index)
        on: set[str] = set()  # entities with a value on this frame
        self._log_images(frame)
        self._log_joints(frame, on)
        source, intervention, labeled = self._log_control(frame, on)
        self._log_gate(frame, on)
        self._count(source, intervention, labeled)
        self._on = on
        self.frame_index += 1
        self.index += 1
        self._unflushed += 1
        if self.flush_every and self._unflushed >= self.flush_every:
            self.flush()

    def _log_images(self, frame: Mapping[str, Any]) -> None:
        for key, value in frame.items():
            if key.startswith(IMAGES_PREFIX) and value is not None:
                img = np.asarray(value)
                if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
                    img = np.transpose(img, (1, 2, 0))  # CHW → HWC
                if img.dtype != np.uint8:
                    img = (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
                self.rec.log(f"{CAMERA}/{key[len(IMAGES_PREFIX) :]}", rr.Image(img))

    def _log_joints(self, frame: Mapping[str, Any], on: set[str]) -> None:
        """Per-joint overlays of state / executed / policy / expert, and the environment state."""
        series = {name: _vector(frame.get(key)) for name, (key, _, _) in JOINT_SERIES.items()}
        for j, joint in enumerate(self.motor_names):
            for name, (_, color, width) in JOINT_SERIES.items():
                vec = series[name]
                path = f"{JOINTS}/{joint}/{name}"
                self._style(path, lambda c=color, w=width, n=name: rr.SeriesLines(colors=[c], widths=[w], names=[n]))
                self._log_or_clear(path, float(vec[j]) if vec is not None and j < vec.size else None, on)
        env = _vector(frame.get(OBS_ENV_STATE))
        if env is not None:
            self.rec.log(ENV_STATE, rr.Scalars(env))

    def _log_control(self, frame: Mapping[str, Any], on: set[str]) -> tuple[int | None, bool, bool]:
        """The control timeline; returns (control source or None, intervention, expert-labeled)."""
        intervention = bool(_scalar(frame.get(INTERVENTION), 0.0))
        self._style(
            f"{CONTROL}/intervention",
            lambda: rr.SeriesLines(colors=[(214, 39, 40)], widths=[1.5], names=["intervention"]),
        )
        self._push(f"{CONTROL}/intervention", float(intervention))
        src = _scalar(frame.get(CONTROL_SOURCE))
        source = int(src) if math.isfinite(src) else None
        for s in ControlSource:
            path = f"{CONTROL}/source/{s.name.lower()}"
            self._style(
                path, lambda s=s: rr.SeriesLines(colors=[SOURCE_COLORS[s]], widths=[BAR_WIDTH], names=[s.name.lower()])
            )
            self._log_or_clear(path, Y_SOURCE if source == int(s) else None, on)
        labeled = bool(_scalar(frame.get(EXPERT_LABELED), 0.0))
        self._style(
            f"{CONTROL}/expert_labeled",
            lambda: rr.SeriesLines(colors=[(44, 160, 44)], widths=[BAR_WIDTH / 2], names=["expert label"]),
        )
        self._log_or_clear(f"{CONTROL}/expert_labeled", Y_LABELED if labeled else None, on)
        seg = _scalar(frame.get(SEGMENT), 0.0)
        for s in (Segment.RECOVERY, Segment.CORRECTION):
            path = f"{CONTROL}/segment/{s.name.lower()}"
            self._style(
                path, lambda s=s: rr.SeriesLines(colors=[SEGMENT_COLORS[s]], widths=[BAR_WIDTH], names=[s.name.lower()])
            )
            self._log_or_clear(path, Y_SEGMENT if int(seg) == int(s) else None, on)
        return source, intervention, labeled

    def _log_gate(self, frame: Mapping[str, Any], on: set[str]) -> None:
        """The gate signal and one constant line per threshold."""
        self._style(
            f"{GATE}/score", lambda: rr.SeriesLines(colors=[(23, 190, 207)], widths=[2.0], names=["gate score"])
        )
        self._log_or_clear(f"{GATE}/score", _scalar(frame.get(GATE_SCORE)), on)
        for name, value in self._thresholds.items():
            path = f"{GATE}/threshold/{name}"
            self._style(path, lambda n=name: rr.SeriesLines(colors=[(127, 127, 127)], widths=[1.0], names=[n]))
            self._push(path, value)

    def _count(self, source: int | None, intervention: bool, labeled: bool) -> None:
        """Update the episode counters; log a handover event when the control source changes."""
        if source is not None:
            name = _source_name(source)
            self._source_frames[name] = self._source_frames.get(name, 0) + 1
            if self._prev_source is not None and source != self._prev_source:
                self._counts["handovers"] += 1
                self._event(f"frame {self.frame_index}: {_source_name(self._prev_source)} → {name}", "WARN")
            self._prev_source = source
        if intervention and not self._prev_intervention:
            self._counts["interventions"] += 1
        self._prev_intervention = intervention
        self._counts["frames"] += 1
        self._counts["intervention_frames"] += int(intervention)
        self._counts["expert_labels"] += int(labeled)

    def end_episode(self, success: bool | None) -> None:
        """Close the episode: success marker on its last frame, final metadata text with counts.

        Args:
            success: the episode's outcome (None: unknown, no marker).
        """
        last_frame, last_index = max(self.frame_index - 1, 0), max(self.index - 1, 0)
        self._set_time(last_frame, last_index)
        if success is not None:
            path = f"{CONTROL}/success"
            color = (44, 160, 44) if success else (214, 39, 40)
            self.rec.log(
                path,
                rr.Scalars(Y_SUCCESS),
                rr.SeriesPoints(
                    colors=[color],
                    markers=["diamond" if success else "cross"],
                    marker_sizes=[8.0],
                    names=["success" if success else "failure"],
                ),
            )
        self._log_text(success, final=True)
        outcome = "unknown" if success is None else ("SUCCESS" if success else "FAILURE")
        self._event(
            f"episode {self._meta.get('episode_index', '?')} ended: {outcome} after {self._counts['frames']} frames",
            "INFO" if success or success is None else "ERROR",
        )
        # Clear the bars so the next episode (live / round replay) does not connect to this one.
        self._set_time(last_frame + 1, last_index + 1)
        for path in self._on:
            self._push_clear(path)
        self._on = set()
        self.flush()


# --------------------------------------------------------------------------------------------------------------
# Live view


class LiveView:
    """Live rerun view for the collection / DAgger loop; same entities and layout as the dataset replay.

    Args:
        app_id: rerun application id (the viewer groups recordings by it).
        save_path: write everything to this `.rrd` (headless use). Can be combined with `spawn`.
        spawn: open / connect to a native viewer. Without a display it is skipped with a warning; then a
            `save_path` is required (ConfigError otherwise), so nothing is silently lost.
        motor_names: joint names.
        fps: frames per second (for the `timestamp` timeline).

    The blueprint is sent with the first frame (when the cameras are known). Time panel on `index`, a running
    frame counter across episodes.
    """

    def __init__(
        self,
        app_id: str,
        save_path: Path | str | None = None,
        spawn: bool = True,
        *,
        motor_names: Sequence[str] = MOTOR_NAMES,
        fps: float | None = 50.0,
    ):
        self.save_path = Path(save_path) if save_path is not None else None
        self.rec = rr.RecordingStream(app_id)
        sinks: list[Any] = []
        if spawn and has_display():
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        elif spawn:
            logger.warning(
                "No display for the rerun viewer; %s",
                f"saving to {self.save_path}" if self.save_path else "no save path",
            )
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path)))
        if not sinks:
            raise ConfigError(
                "LiveView has nowhere to log: no display for spawn=True and no save_path; pass save_path=...rrd"
            )
        self.rec.set_sinks(*sinks)
        # Flush every 10 frames (0.2 s at 50 fps): live enough for an operator, cheap enough for 50 Hz.
        self.logger = EpisodeLogger(self.rec, motor_names, fps, flush_every=10)
        self._blueprint_sent = False
        self._env_state = False

    def start_episode(self, meta: Mapping[str, Any] | None = None) -> None:
        """Begin an episode (see `EpisodeLogger.start_episode` for `meta`)."""
        self.logger.start_episode(meta)

    def log_frame(self, frame: Mapping[str, Any], step: int) -> None:
        """Log a recorder frame at episode step `step` (0-based); see `EpisodeLogger.log_frame`."""
        if not self._blueprint_sent:
            cams = [k[len(IMAGES_PREFIX) :] for k in frame if k.startswith(IMAGES_PREFIX)]
            bp = build_blueprint(
                cams, self.logger.motor_names, env_state=OBS_ENV_STATE in frame, timeline=TIMELINE_INDEX, live=True
            )
            self.rec.send_blueprint(bp, make_active=True, make_default=True)
            self._blueprint_sent = True
        self.logger.log_frame(frame, frame_index=step)

    def end_episode(self, success: bool | None) -> None:
        """Mark the episode's outcome on its last frame."""
        self.logger.end_episode(success)

    def close(self) -> None:
        """Flush and close the sinks (the `.rrd` is complete after this)."""
        self.logger.flush()
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
