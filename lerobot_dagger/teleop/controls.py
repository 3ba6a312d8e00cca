"""What an operator's device says each control step, the controls' names and key map, and the scripted device.

A device (`devices.make_device`) is read once per control step and returns a `Command`: an end-effector motion of
the arm being driven, a gripper command, and discrete events. Every device, the scripted one included, speaks this
one vocabulary, so the session (`session.run_teleop`) never knows which device it reads.

Events:
    pause     pause / resume the scene (nothing is recorded while paused)
    correct   take over from the policy / hand back to it
    arm       switch the arm being driven (left ↔ right)
    success   mark the episode a success and save it
    failure   mark the episode a failure and save it
    rerecord  discard the episode and record the same seed again
    discard   discard the episode and go on with the next seed
    stop      stop the session (the episode in progress is discarded)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lerobot_dagger.errors import ConfigError

EVENTS = ("pause", "correct", "arm", "success", "failure", "rerecord", "discard", "stop")

#: The keyboard's controls, printed at start and shown in the view (the device adapters bind them).
KEY_MAP = {
    "space": "pause", "tab": "correct", "a": "arm", "s": "success", "f": "failure", "r": "rerecord",
    "backspace": "discard", "esc": "stop",
}
MOTION_KEYS = {"arrows": "move x / y", "shift / right shift": "move down / up",
               "left / right ctrl": "close / open the gripper"}


@dataclass(frozen=True)
class Command:
    """One control step's reading of a device.

    Attributes:
        move: (3,) end-effector motion of the driven arm in [-1, 1] per world axis (x, y, z); scaled by
            `TeleopSettings.step_size` (m per step at full deflection).
        rotate: (3,) rotation rates in [-1, 1] about the world axes (SpaceMouse), scaled by `rotation_step`.
        gripper: -1 close, 0 hold, +1 open (scaled by `gripper_step` per step).
        events: names from `EVENTS` that fired this step.
    """

    move: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gripper: float = 0.0
    events: frozenset[str] = frozenset()


IDLE = Command()


def controls_text(device: str) -> str:
    """The controls of `device` as a few lines (printed at start, logged to the view)."""
    if device in ("keyboard", "scripted"):
        keys = ", ".join(f"{k} = {v}" for k, v in {**KEY_MAP, **MOTION_KEYS}.items())
        return f"controls ({device}): {keys}"
    if device == "gamepad":
        return ("controls (gamepad, LeRobot's mapping): left stick x / y, right stick z; RB held = take over "
                "(release = hand back); Y success, A failure, X re-record; LT / RT close / open the gripper")
    return ("controls (spacemouse): push / pull / twist = motion of the driven arm; left button = take over / "
            "hand back; right button = toggle the gripper; keyboard keys for the rest when pynput is available")


@dataclass(frozen=True)
class ScriptedEvent:
    """One entry of a scripted session: at control tick `step` (counted from the session's start, paused ticks
    included) fire `event` (a name of `EVENTS`), or hold `move` / `rotate` / `gripper` for `steps` ticks."""

    step: int
    event: str | None = None
    move: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gripper: float = 0.0
    steps: int = 1


class ScriptedDevice:
    """A device that replays `ScriptedEvent`s: how the tests (and headless demos) drive a teleop session."""

    name = "scripted"

    def __init__(self, events: Sequence[ScriptedEvent | dict]):
        self.events = [e if isinstance(e, ScriptedEvent) else _event(e, i) for i, e in enumerate(events)]
        for i, e in enumerate(self.events):
            if e.event is not None and e.event not in EVENTS:
                raise ConfigError(f"scripted event {i}: event={e.event!r} is invalid; expected one of {list(EVENTS)}")
            if e.step < 0 or e.steps < 1:
                raise ConfigError(f"scripted event {i}: step={e.step}, steps={e.steps}; expected step >= 0, steps >= 1")
        self.tick = 0

    @classmethod
    def from_file(cls, path: str | Path) -> ScriptedDevice:
        """From a JSON list of `ScriptedEvent` fields, e.g. `[{"step": 40, "event": "correct"}, ...]`."""
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"teleop.events={str(path)!r} is invalid: {e}; expected a JSON list of events") from None
        if not isinstance(doc, list):
            raise ConfigError(f"teleop.events={str(path)!r} holds a {type(doc).__name__}; expected a JSON list")
        return cls(doc)

    def read(self) -> Command:
        t, self.tick = self.tick, self.tick + 1
        events = frozenset(e.event for e in self.events if e.event is not None and e.step == t)
        held = [e for e in self.events if e.event is None and e.step <= t < e.step + e.steps]
        move = np.sum([e.move for e in held], axis=0) if held else np.zeros(3)
        rotate = np.sum([e.rotate for e in held], axis=0) if held else np.zeros(3)
        gripper = float(sum(e.gripper for e in held))
        return Command(np.clip(move, -1, 1), np.clip(rotate, -1, 1), float(np.clip(gripper, -1, 1)), events)

    def close(self) -> None:
        pass


def _event(d: dict, i: int) -> ScriptedEvent:
    known = set(ScriptedEvent.__dataclass_fields__)
    unknown = sorted(set(d) - known)
    if unknown or "step" not in d:
        raise ConfigError(f"scripted event {i}: {d!r} is invalid; expected the keys {sorted(known)} with 'step'")
    return ScriptedEvent(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
