"""Input devices for the teleop session: keyboard and gamepad through LeRobot's own teleoperators, a SpaceMouse
through `pyspacemouse`, and the scripted device. Each reads into one `controls.Command` per control step.

Every device package is optional (`pip install "lerobot-dagger[teleop]"`: pynput, pygame, hidapi,
pyspacemouse); a missing one, or a machine where it cannot capture input, is refused with a message naming what
to install or use instead, before the scene is built.
"""

from __future__ import annotations

import importlib.util
import queue

import numpy as np

from lerobot_dagger.errors import DaggerError
from lerobot_dagger.teleop.controls import KEY_MAP, Command, ScriptedDevice

DEVICES = ("keyboard", "gamepad", "spacemouse", "scripted")
INSTALL = 'pip install "lerobot-dagger[teleop]"'


class DeviceUnavailableError(DaggerError, RuntimeError):
    """A teleop device's package is missing or the device cannot be opened (the message says what to do)."""


def require_package(module: str, device: str) -> None:
    """Raise `DeviceUnavailableError` naming the extra to install when `module` cannot be imported."""
    if importlib.util.find_spec(module) is None:
        raise DeviceUnavailableError(
            f"the {device} device needs the Python package {module!r}, which is not installed; "
            f"install the teleop extra: {INSTALL} (or drive the session with --teleop.device=scripted)"
        )


def make_device(settings):
    """The device of `settings` (`config.TeleopSettings`), opened. Raises `DeviceUnavailableError`."""
    if settings.device == "scripted":
        return ScriptedDevice.from_file(settings.events) if settings.events is not None else ScriptedDevice([])
    if settings.device == "keyboard":
        return KeyboardDevice()
    if settings.device == "gamepad":
        return GamepadDevice()
    return SpaceMouseDevice()


class KeyboardDevice:
    """LeRobot's `keyboard_ee` teleoperator for motion (arrows x / y, shifts z, ctrl keys gripper) and a pynput
    listener of its own for the session keys of `controls.KEY_MAP`."""

    name = "keyboard"

    def __init__(self):
        require_package("pynput", "keyboard")
        from lerobot.teleoperators.keyboard import KeyboardEndEffectorTeleop, KeyboardEndEffectorTeleopConfig
        from pynput import keyboard

        self._teleop = KeyboardEndEffectorTeleop(KeyboardEndEffectorTeleopConfig(use_gripper=True))
        self._teleop.connect()
        if not self._teleop.is_connected:
            raise DeviceUnavailableError(
                "pynput cannot capture the keyboard here (it needs an X11 session, a Windows desktop or macOS with "
                "input monitoring; not Wayland or a headless machine); use --teleop.device=gamepad or scripted"
            )
        self._events: queue.Queue[str] = queue.Queue()
        names = {keyboard.Key.space: "space", keyboard.Key.tab: "tab", keyboard.Key.backspace: "backspace",
                 keyboard.Key.esc: "esc"}

        def on_press(key):
            name = names.get(key, getattr(key, "char", None))
            if name in KEY_MAP:
                self._events.put(KEY_MAP[name])

        self._listener = keyboard.Listener(on_press=on_press)
        self._listener.start()

    def read(self) -> Command:
        a = self._teleop.get_action()
        events = set()
        while not self._events.empty():
            events.add(self._events.get_nowait())
        # keyboard_ee: delta_y is -1 for "up" (away from the operator), gripper 0 close / 1 stay / 2 open.
        move = np.array([a.get("delta_x", 0.0), -a.get("delta_y", 0.0), a.get("delta_z", 0.0)], dtype=np.float64)
        return Command(move=move, gripper=float(a.get("gripper", 1.0)) - 1.0, events=frozenset(events))

    def close(self) -> None:
        self._listener.stop()
        if self._teleop.is_connected:
            self._teleop.disconnect()


class GamepadDevice:
    """LeRobot's `gamepad` teleoperator (pygame, hidapi fallback) with its own mapping: sticks move the driven arm,
    RB held = take over (released = hand back), Y success, A failure, X re-record."""

    name = "gamepad"

    def __init__(self):
        if importlib.util.find_spec("pygame") is None:
            require_package("hid", "gamepad")
        from lerobot.teleoperators.gamepad import GamepadTeleop, GamepadTeleopConfig
        from lerobot.teleoperators.utils import TeleopEvents

        self._events_enum = TeleopEvents
        self._teleop = GamepadTeleop(GamepadTeleopConfig(use_gripper=True))
        try:
            self._teleop.connect()
        except Exception as e:  # noqa: BLE001  (pygame / hid raise their own types when no pad is plugged in)
            raise DeviceUnavailableError(f"no gamepad could be opened ({e}); plug one in or use another device") from e
        self._correcting = False

    def read(self) -> Command:
        a = self._teleop.get_action()
        ev = self._teleop.get_teleop_events()
        events = set()
        held = bool(ev.get(self._events_enum.IS_INTERVENTION, False))
        if held != self._correcting:
            events.add("correct")
            self._correcting = held
        if ev.get(self._events_enum.RERECORD_EPISODE, False):
            events.add("rerecord")
        elif ev.get(self._events_enum.TERMINATE_EPISODE, False):
            events.add("success" if ev.get(self._events_enum.SUCCESS, False) else "failure")
        move = np.array([a.get("delta_x", 0.0), a.get("delta_y", 0.0), a.get("delta_z", 0.0)], dtype=np.float64)
        return Command(move=np.clip(move, -1, 1), gripper=float(a.get("gripper", 1.0)) - 1.0, events=frozenset(events))

    def close(self) -> None:
        self._teleop.disconnect()


class SpaceMouseDevice:
    """A 3Dconnexion SpaceMouse through `pyspacemouse`: translation and rotation of the driven arm; left button =
    take over / hand back, right button = toggle the gripper."""

    name = "spacemouse"

    def __init__(self):
        require_package("pyspacemouse", "spacemouse")
        import pyspacemouse

        self._mouse = pyspacemouse
        if not pyspacemouse.open():
            raise DeviceUnavailableError("no SpaceMouse could be opened (is it plugged in, with hidapi permissions?)")
        self._buttons = [0, 0]
        self._gripper_open = True

    def read(self) -> Command:
        s = self._mouse.read()
        buttons = list(getattr(s, "buttons", [0, 0]))[:2] + [0] * max(0, 2 - len(getattr(s, "buttons", [])))
        pressed = [b and not p for b, p in zip(buttons, self._buttons, strict=False)]
        self._buttons = buttons
        events = {"correct"} if pressed[0] else set()
        if pressed[1]:
            self._gripper_open = not self._gripper_open
        return Command(move=np.array([s.x, s.y, s.z], dtype=np.float64),
                       rotate=np.array([s.roll, s.pitch, s.yaw], dtype=np.float64),
                       gripper=1.0 if self._gripper_open else -1.0, events=frozenset(events))

    def close(self) -> None:
        self._mouse.close()
