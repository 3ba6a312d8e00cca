"""A person corrects a policy in the simulated scene: watch it act, take over, correct, hand back; the episode is
recorded exactly as the scripted path records it.

States of a session: AUTONOMOUS (the policy acts) ⇄ CORRECTING (the person acts), and PAUSED on top of either
(the scene stands still and nothing is recorded), as in LeRobot's `lerobot-rollout --strategy.type=dagger`. Every
step the policy proposes an action (kept as `policy_action`, also while the person acts); the person's actions
are the labels (`control_source=human`, `intervention=True`, `expert_labeled=True`, `segment=correction`).

Handovers are smooth: at takeover the person's first target is the commanded pose (`operator.HumanArms`); at
hand-back the executed action moves from the last human action to the policy's proposals over
`TeleopSettings.handover_steps` steps (the blend is what `executed_action` records). The policy's queued chunk is
dropped at each handover, as in `rollout`.

Episodes end at the scene's time limit, `collection.post_success_steps` after the first success, or when the
person marks success / failure (saved with the mark), re-records (discarded, same seed again) or discards
(discarded, next seed). Pacing is real time at the scene's 50 Hz (`slow_motion` > 1 slows it down); headless
tests pace nothing.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from lerobot_dagger import schema
from lerobot_dagger.checkpoints import checkpoint_hash
from lerobot_dagger.collection import FPS
from lerobot_dagger.config import CollectionSettings, CostSettings, SceneSettings, TeleopSettings
from lerobot_dagger.envs.aloha.tasks import objects_within_reach
from lerobot_dagger.errors import ConfigError, Interrupted
from lerobot_dagger.policy_runner import PolicyRunner
from lerobot_dagger.provenance import EpisodeMeta
from lerobot_dagger.rollout import make_frame
from lerobot_dagger.strategies.base import Decision
from lerobot_dagger.teleop.controls import KEY_MAP, MOTION_KEYS, controls_text
from lerobot_dagger.teleop.operator import HumanArms

logger = logging.getLogger(__name__)

_HUMAN = Decision(schema.ControlSource.HUMAN, labeled=True, intervention=True, segment=schema.Segment.CORRECTION)
_POLICY = Decision(schema.ControlSource.POLICY, labeled=False)


@dataclass
class TeleopReport:
    """What a session did: saved episode indices, discarded episodes, marks, and per saved episode the ticks."""

    saved: list[int] = field(default_factory=list)
    discarded: int = 0
    rerecorded: int = 0
    marks: list[str | None] = field(default_factory=list)
    stopped: bool = False


def run_teleop(
    recorder,
    *,
    checkpoint: str,
    scene: SceneSettings,
    collection: CollectionSettings,
    teleop: TeleopSettings,
    seeds: list[int],
    round_index: int,
    device,
    cost: CostSettings | None = None,
    live=None,
) -> TeleopReport:
    """Run a teleop session over `seeds` (one episode each, re-recorded ones repeat their seed) into `recorder`
    (a `DaggerRecorder` open on the dataset), reading `device` (`devices.make_device`; the caller closes it).

    `live`: a `rerun_logging.LiveView`. Raises `Interrupted` on Ctrl-C (saved episodes are kept).
    """
    cost = cost or CostSettings()
    env = scene.make_env()
    policy = PolicyRunner(checkpoint, "cpu")
    arms = HumanArms(env.unwrapped.model, step_size=teleop.step_size, rotation_step=teleop.rotation_step,
                     gripper_step=teleop.gripper_step, arm=teleop.arm)
    print(controls_text(device.name), flush=True)
    viewer = open_viewer(env, teleop)
    report = TeleopReport()
    params = {"type": "teleop", "device": device.name, "step_size": teleop.step_size,
              "handover_steps": teleop.handover_steps}
    ckpt_hash = checkpoint_hash(checkpoint)
    pace = _Pacer(teleop)
    try:
        queue = list(seeds)
        while queue and not report.stopped:
            seed = queue[0]
            outcome, mark, success, labels = _episode(env, policy, arms, device, recorder, seed, collection, teleop,
                                                      live, viewer, pace)
            if outcome == "rerecord":
                recorder.discard_episode()
                report.rerecorded += 1
                continue
            queue.pop(0)
            if outcome in ("discard", "stop"):
                recorder.discard_episode()
                report.discarded += outcome == "discard"
                report.stopped = outcome == "stop"
                continue
            report.saved.append(recorder.save_episode(EpisodeMeta(
                round=round_index, strategy="teleop", strategy_params=params, checkpoint_path=str(checkpoint),
                checkpoint_hash=ckpt_hash, seed=seed, success=success if mark is None else mark == "success",
                expert_cost=cost.cost(labels), extra={"mark": mark, "sim_success": success, "device": device.name,
                                                      **({"out_of_reach": True} if outcome == "out_of_reach" else {})},
            )))
            report.marks.append(mark)
    except KeyboardInterrupt:
        raise Interrupted(f"{len(report.saved)} teleop episodes saved; the episode in progress was discarded") from None
    finally:
        close_viewer(viewer)
        env.close()
    return report


def _episode(env, policy, arms, device, recorder, seed, collection, teleop, live, viewer, pace):
    """One episode; returns (outcome: "saved" | "out_of_reach" | "rerecord" | "discard" | "stop", mark or None, sim
    success, the number of human-labelled frames). "out_of_reach": saved, ended before success at the first state with
    an object out of the arms' reach (as `rollout.run_episode` ends it)."""
    obs, _ = env.reset(seed=seed)
    policy.reset()
    commanded = np.asarray(obs["agent_pos"], dtype=np.float32)
    correcting = paused = False
    blend_from, blend_left = None, 0
    success_step, t, labels = None, 0, 0
    if live is not None:
        live.start_episode({"strategy": "teleop", "seed": seed})
    while True:
        cmd = device.read()
        for ev in sorted(cmd.events):
            if ev == "pause":
                paused = not paused
            elif ev == "arm":
                logger.info("driving the %s arm", arms.switch_arm())
            elif ev == "correct":
                policy.handover()  # the queued chunk was planned for a different situation
                if correcting:
                    blend_from, blend_left = commanded.copy(), teleop.handover_steps
                else:
                    arms.take_over(commanded)
                correcting = not correcting
            elif ev in ("success", "failure"):
                return _end(live, "saved", ev, success_step is not None, labels)
            elif ev in ("rerecord", "discard", "stop"):
                return _end(live, ev, None, success_step is not None, labels)
        if viewer is not None:
            viewer.sync()
        if paused:
            pace.wait()
            continue
        proposal = policy.act(obs)
        if correcting:
            executed, decision = arms.step(cmd), _HUMAN
            labels += 1
        else:
            executed, decision = np.asarray(proposal, dtype=np.float32), _POLICY
            if blend_left > 0:  # hand-back: move to the policy's proposals over handover_steps steps
                w = 1.0 - blend_left / (teleop.handover_steps + 1)
                executed = (blend_from + w * (executed - blend_from)).astype(np.float32)
                blend_left -= 1
        frame = make_frame(obs, recorder.features, decision, executed if correcting else None, executed, proposal)
        recorder.add_frame(frame)
        if live is not None:
            live.log_frame(frame, t)
        obs, _, _, truncated, info = env.step(executed)
        commanded = executed
        t += 1
        if success_step is None and info["is_success"]:
            success_step = t
        pace.wait()
        if truncated or (success_step is not None and t - success_step >= collection.post_success_steps):
            return _end(live, "saved", None, success_step is not None, labels)
        if success_step is None and not objects_within_reach(env.unwrapped.get_state().environment_state):
            logger.info("seed %d: an object left the arms' reach at step %d; the episode ends, saved", seed, t)
            return _end(live, "out_of_reach", None, False, labels)


def _end(live, outcome, mark, success, labels):
    if live is not None:
        live.end_episode(success if mark is None else mark == "success")
    return outcome, mark, success, labels


class _Pacer:
    """Real-time pacing: one control step per `slow_motion / FPS` seconds of wall time (none when not real time)."""

    def __init__(self, teleop: TeleopSettings):
        self.period = teleop.slow_motion / FPS if teleop.realtime else 0.0
        self.next = time.perf_counter() + self.period

    def wait(self) -> None:
        if self.period:
            delay = self.next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            self.next = max(self.next + self.period, time.perf_counter())


def open_viewer(env, teleop: TeleopSettings):
    """MuJoCo's passive viewer on the scene's model and data when a display exists (`teleop.viewer`)."""
    import os

    if teleop.viewer == "off" or (teleop.viewer == "auto" and not os.environ.get("DISPLAY")):
        return None
    if not os.environ.get("DISPLAY"):
        raise ConfigError("teleop.viewer='on' needs a display (DISPLAY is unset); run under X or Xvfb, or "
                          "--teleop.viewer=off and watch the rerun view")
    import mujoco.viewer

    with contextlib.suppress(Exception):
        viewer = mujoco.viewer.launch_passive(env.unwrapped.model, env.unwrapped.data, show_left_ui=False,
                                              show_right_ui=False)
        with contextlib.suppress(Exception):  # the controls, overlaid on the window
            keys = {**KEY_MAP, **MOTION_KEYS}
            viewer.set_texts((None, None, "\n".join(keys), "\n".join(keys.values())))
        return viewer
    logger.warning("MuJoCo's viewer could not open on DISPLAY=%s; go on with the rerun view", os.environ["DISPLAY"])
    return None


def close_viewer(viewer) -> None:
    """Close the passive viewer and wait for its render thread to stop (bounded): a process that exits while that
    thread still tears down its GL context segfaults at exit under X (seen under Xvfb)."""
    if viewer is None:
        return
    viewer.close()
    deadline = time.perf_counter() + 5.0
    while viewer.is_running() and time.perf_counter() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)  # the thread's last GL calls after is_running() turns False
