"""`EpisodeBuffer`: the columns of the episode being recorded, validated frame by frame as they are copied in."""

from __future__ import annotations

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.errors import FrameValidationError
from lerobot_dagger.validation import ENUMS, NAN_ALLOWED, FrameValidator


class EpisodeBuffer:
    """Columnar buffer of the current episode: `add(frame)` validates one frame against the feature specs while
    copying it into row `n` of preallocated per-key arrays, and only then advances `n`, so a rejected frame leaves no
    trace. Float features of one dtype share one (capacity, width) block (finite-required keys first, NaN-allowed keys
    last), so finiteness is two `np.isfinite` / `np.isinf` calls per frame; shape-(1,) features are (capacity, 1)
    columns. Anything off the fast path (non-ndarray values, other dtypes/shapes, a failed check) goes through
    `FrameValidator.check_value`, which accepts what it accepts and raises the message naming the key.
    Images / video frames are kept as per-frame copies (they go through LeRobot's encoder).
    """

    def __init__(self, validator: FrameValidator, capacity: int = 256):
        self._v = validator
        feats = validator.features
        self.required = [k for k in feats if k not in schema.SAVE_FILLED]
        self._n_required = len(self.required)
        self.image_keys = [k for k in self.required if feats[k]["dtype"] in ("image", "video")]
        self._spec = {}  # key -> (shape, allowed dtype kinds)
        for k in self.required:
            dt = feats[k]["dtype"]
            kinds = (
                "b" if dt == "bool" else ("iu" if dt.startswith("int") else ("fiu" if dt.startswith("float") else ""))
            )
            self._spec[k] = (tuple(feats[k]["shape"]), kinds)
        floats = [k for k in self.required if feats[k]["dtype"].startswith("float")]
        self._float_groups = []  # (dtype, [keys], n_finite_width)
        for dt in dict.fromkeys(feats[k]["dtype"] for k in floats):
            keys = [k for k in floats if feats[k]["dtype"] == dt]
            keys = [k for k in keys if k not in NAN_ALLOWED] + [k for k in keys if k in NAN_ALLOWED]
            nf = sum(int(np.prod(feats[k]["shape"])) for k in keys if k not in NAN_ALLOWED)
            self._float_groups.append((np.dtype(dt), keys, nf))
        self._others = [k for k in self.required if k not in floats and k not in self.image_keys]
        self._array_keys = [k for k in self.required if k not in self.image_keys]
        self._enums = [(k, {int(m) for m in ENUMS[k]}) for k in self.required if k in ENUMS]
        self._alloc(capacity)

    def _alloc(self, capacity: int, keep: int = 0) -> None:
        feats = self._v.features
        old = getattr(self, "cols", None)
        self.capacity = capacity
        self.cols: dict[str, np.ndarray] = {}
        self._blocks = []
        for dt, keys, nf in self._float_groups:
            widths = [int(np.prod(feats[k]["shape"])) for k in keys]
            block = np.empty((capacity, sum(widths)), dt)
            off = 0
            for k, w in zip(keys, widths, strict=True):
                self.cols[k] = block[:, off : off + w]
                off += w
            self._blocks.append((block, nf))
        for k in self._others:
            self.cols[k] = np.empty((capacity, *feats[k]["shape"]), np.dtype(feats[k]["dtype"]))
        self._plan = [(k, self.cols[k], *self._spec[k]) for k in self._array_keys]
        self._checks = [(block, block[:, :nf], nf, block[:, nf:], nf < block.shape[1]) for block, nf in self._blocks]
        if old is not None and keep:
            for k, a in old.items():
                self.cols[k][:keep] = a[:keep]
        if old is None or not keep:
            self.n = 0
            self.images = {k: [] for k in self.image_keys}
            self.tasks: dict[int, str] = {}
            self.rounds: dict[int, int] = {}

    def reset(self) -> None:
        """Drop the buffered frames."""
        self._alloc(max(256, self.capacity))

    def take(self) -> tuple[int, dict[str, np.ndarray], dict[str, list], dict[int, str], dict[int, int]]:
        """Hand the episode over (views of this episode's arrays) and start a fresh buffer."""
        n, cols, images, tasks, rounds = self.n, self.cols, self.images, self.tasks, self.rounds
        out = {k: a[:n] for k, a in cols.items()}
        self._alloc(max(256, n + 16))
        return n, out, images, tasks, rounds

    def restore(self, n, cols, images, tasks, rounds) -> None:
        """Undo `take` (the caller could not save the episode)."""
        self._alloc(max(256, n + 16))
        for k, a in cols.items():
            self.cols[k][:n] = a
        self.n, self.images, self.tasks, self.rounds = n, images, tasks, rounds

    def add(self, frame: dict) -> None:
        n = self.n
        if n == self.capacity:
            self._alloc(2 * self.capacity, keep=n)
        has_task, has_round = "task" in frame, schema.DAGGER_ROUND in frame
        if len(frame) - has_task - has_round != self._n_required:
            self._v(frame)  # raises the missing / unexpected key message
        slow = self._v.check_value
        ndarray = np.ndarray
        try:
            for key, col, shape, kinds in self._plan:
                v = frame[key]
                if type(v) is ndarray and v.shape == shape and v.dtype.kind in kinds:
                    col[n] = v
                else:
                    col[n] = slow(key, v)
            imgs = {k: slow(k, frame[k]) for k in self.image_keys}
        except KeyError:
            self._v(frame)  # raises the missing key message
            raise
        count, isfinite, isinf = np.count_nonzero, np.isfinite, np.isinf
        for block, finite, nf, nan_ok, has_nan_ok in self._checks:
            if count(isfinite(finite[n])) != nf or (has_nan_ok and count(isinf(nan_ok[n]))):
                for key, col, _, _ in self._plan:  # find the key; the slow path raises naming it
                    if col.base is block:
                        slow(key, frame[key])
                raise FrameValidationError("frame has non-finite float values")  # not reached
        for key, valid in self._enums:
            if int(self.cols[key][n, 0]) not in valid:
                slow(key, frame[key])
        if has_task:
            task = frame["task"]
            if not isinstance(task, str):
                raise FrameValidationError(f"frame key 'task' must be a str, got {type(task).__name__}")
        rnd = slow(schema.DAGGER_ROUND, frame[schema.DAGGER_ROUND]) if has_round else None
        # -- accepted: commit the row
        for k, a in imgs.items():
            self.images[k].append(a)
        if has_task:
            self.tasks[n] = task
        if rnd is not None:
            self.rounds[n] = int(rnd[0])
        self.n = n + 1
