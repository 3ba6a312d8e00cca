"""Frame and feature checks of the recorder: every frame is validated before it is buffered.

`FrameValidator` checks one frame against LeRobot feature specs: exact key set, shape, dtype, finiteness (NaN
allowed only where a value may be absent: `NAN_ALLOWED`), enum ranges; it raises `FrameValidationError` naming
the key. `feature_mismatches` lists the differences between two feature dicts (the one comparison used wherever
datasets or a dataset and a request are compared).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.errors import DatasetMismatchError, FrameValidationError

#: Keys whose float values may be NaN (absent); observations, `action` and `executed_action` must be finite.
NAN_ALLOWED = frozenset({schema.GATE_SCORE, schema.POLICY_ACTION, schema.EXPERT_ACTION})
#: Integer keys holding an enum value.
ENUMS = {schema.CONTROL_SOURCE: schema.ControlSource, schema.SEGMENT: schema.Segment}
#: Columns LeRobot adds to every dataset (never part of a frame).
LEROBOT_DEFAULT_KEYS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})


def feature_mismatches(expected: dict[str, dict], actual: dict[str, dict], *, names: bool = True) -> list[str]:
    """Human-readable differences between two LeRobot feature dicts: missing / extra keys, dtype, shape and (with
    `names`) names; video info and LeRobot's default columns are ignored."""
    diffs = []
    exp = {k: v for k, v in expected.items() if k not in LEROBOT_DEFAULT_KEYS}
    act = {k: v for k, v in actual.items() if k not in LEROBOT_DEFAULT_KEYS}
    for k in sorted(set(exp) - set(act)):
        diffs.append(f"feature {k!r} missing from the dataset")
    for k in sorted(set(act) - set(exp)):
        diffs.append(f"dataset has extra feature {k!r}")
    for k in sorted(set(exp) & set(act)):
        for attr in ("dtype", "shape", "names") if names else ("dtype", "shape"):
            e, a = exp[k].get(attr), act[k].get(attr)
            if attr == "shape":
                e, a = tuple(e or ()), tuple(a or ())
            if e != a:
                diffs.append(f"feature {k!r}: {attr} {a!r} in the dataset, {e!r} requested")
    return diffs


def check_dagger_features(features: dict[str, dict]) -> None:
    """Raise `DatasetMismatchError` unless `features` hold `action` and the DAgger columns with their specs."""
    missing = [k for k in (schema.ACTION, *schema.DAGGER_KEYS) if k not in features]
    if missing:
        raise DatasetMismatchError(
            f"features lack the DAgger keys {missing}; build them with "
            "`{**schema.observation_features(...), **schema.dagger_features()}`"
        )
    for k in (schema.ACTION, *schema.DAGGER_KEYS):
        want = schema.dagger_features()[k]
        if features[k]["dtype"] != want["dtype"] or (
            tuple(features[k]["shape"]) != tuple(want["shape"]) and features[k]["dtype"] != "float32"
        ):
            raise DatasetMismatchError(f"feature {k!r} must have dtype {want['dtype']!r}, shape {want['shape']}")


class FrameValidator:
    """Validates and normalises one frame against LeRobot feature specs (see module docstring for the rules).

    `__call__(frame)` returns a new dict of numpy arrays with exactly the dtype/shape of the spec (float64 input is
    cast to float32; Python bool/int/float scalars are accepted for shape-(1,) features) or raises
    `FrameValidationError` naming the key. `task` (str) and `dagger_round` are optional.
    """

    def __init__(self, features: dict[str, dict]):
        self.features = {k: v for k, v in features.items() if k not in LEROBOT_DEFAULT_KEYS}
        self.required = set(self.features) - set(schema.SAVE_FILLED)

    def __call__(self, frame: dict) -> dict:
        keys = set(frame) - {"task"}
        missing, extra = self.required - keys, keys - set(self.features)
        if missing or extra:
            raise FrameValidationError(
                f"frame keys do not match the dataset features: missing {sorted(missing)}, unexpected {sorted(extra)}"
            )
        if "task" in frame and not isinstance(frame["task"], str):
            raise FrameValidationError(f"frame key 'task' must be a str, got {type(frame['task']).__name__}")
        out = {}
        for key in keys:
            out[key] = self.check_value(key, frame[key])
        return out

    def check_value(self, key: str, value: Any) -> np.ndarray:
        """`value` of feature `key` as an array of the spec's dtype and shape (a copy), or `FrameValidationError`."""
        spec = self.features[key]
        dtype, shape = spec["dtype"], tuple(spec["shape"])
        if hasattr(value, "detach"):  # torch tensor
            value = value.detach().cpu().numpy()
        arr = np.asarray(value)
        if dtype in ("video", "image"):
            if arr.dtype != np.uint8:
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected uint8 (H, W, 3) image")
            if arr.shape != shape:
                raise FrameValidationError(f"frame key {key!r}: shape {arr.shape}, expected {shape} (H, W, C)")
            return np.array(arr, copy=True)
        if arr.shape == () and shape == (1,):
            arr = arr.reshape(1)
        if arr.shape != shape:
            raise FrameValidationError(f"frame key {key!r}: shape {arr.shape}, expected {shape}")
        kind = arr.dtype.kind
        if dtype == "bool":
            if kind != "b":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected bool")
        elif dtype.startswith("int"):
            if kind not in "iu":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected {dtype} (integer)")
        elif dtype.startswith("float"):
            if kind not in "fiu":
                raise FrameValidationError(f"frame key {key!r}: dtype {arr.dtype}, expected {dtype} (float)")
        else:
            raise FrameValidationError(f"frame key {key!r}: feature dtype {dtype!r} is not supported by the recorder")
        arr = np.array(arr, dtype=np.dtype(dtype), copy=True)
        if dtype.startswith("float"):
            bad = np.isinf(arr) if key in NAN_ALLOWED else ~np.isfinite(arr)
            if bad.any():
                what = "inf" if key in NAN_ALLOWED else "NaN/inf"
                raise FrameValidationError(
                    f"frame key {key!r}: {int(bad.sum())} {what} value(s) at index {np.flatnonzero(bad)[:5].tolist()}"
                )
        if key in ENUMS:
            valid = {int(m) for m in ENUMS[key]}
            if int(arr[0]) not in valid:
                raise FrameValidationError(
                    f"frame key {key!r}: value {int(arr[0])} is not a {ENUMS[key].__name__} ({sorted(valid)})"
                )
        return arr

