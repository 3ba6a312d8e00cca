"""Human corrections in simulation, driven headless by a scripted device: takeover, correction, hand-back, marks,
re-record and discard, continuity at both handovers, missing device packages, and the real viewer under Xvfb."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures import CubePushedOffTable, data_frames, foreign_dataset, load_stock, tiny_run_config

from lerobot_dagger import cli, schema
from lerobot_dagger.collection import collection_seed
from lerobot_dagger.loop import read_progress, run
from lerobot_dagger.provenance import read_episode_table

LENGTH = 40
#: Episode 1: policy 10 steps, take over at tick 10, move the left tool up and close its gripper, hand back
#: at tick 25, mark success at tick 35. Episode 2 starts at tick 36: re-recorded at tick 40; its repeat
#: starts at tick 41 and runs to the time limit with one correction (ticks 45-55), the arm switched to the right.
EVENTS = [
    {"step": 10, "event": "correct"}, {"step": 11, "move": [0, 0, 1], "gripper": -1, "steps": 10},
    {"step": 25, "event": "correct"}, {"step": 35, "event": "success"},
    {"step": 40, "event": "rerecord"},
    {"step": 44, "event": "arm"}, {"step": 45, "event": "correct"}, {"step": 46, "move": [1, 0, 0], "steps": 5},
    {"step": 55, "event": "correct"},
]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    out = run(tiny_run_config(tmp_path_factory.mktemp("teleop") / "run", rounds=0))
    return read_progress(out)["checkpoints"]["0"]


def _teleop(root: Path, checkpoint: str, events: list[dict], tmp_path: Path, *extra: str) -> int:
    path = tmp_path / f"events_{len(list(tmp_path.iterdir()))}.json"
    path.write_text(json.dumps(events))
    return cli.main(["teleop", f"--root={root}", f"--checkpoint={checkpoint}", "--teleop.device=scripted",
                     f"--teleop.events={path}", "--teleop.realtime=false", f"--scene.episode_length={LENGTH}",
                     "--collection.post_success_steps=100", *extra])


def test_a_scripted_session_records_what_the_events_say(checkpoint, tmp_path, capsys):
    root = tmp_path / "ds"
    assert cli.main(["record-demos", f"--root={root}", "--episodes=1", f"--scene.episode_length={LENGTH}"]) == 0
    assert _teleop(root, checkpoint, EVENTS, tmp_path, "--episodes=2") == 0
    out = capsys.readouterr().out
    assert "controls (scripted): space = pause, tab = correct" in out
    table = read_episode_table(root)
    teleop = table[table.dagger_round == 1]
    assert teleop["strategy"].tolist() == ["teleop", "teleop"]
    assert teleop["seed"].tolist() == [collection_seed(0, 1, 0), collection_seed(0, 1, 1)]
    assert teleop["length"].tolist() == [35, LENGTH]  # episode 1 ends when marked, before tick 35 acts
    extras = [json.loads(e) for e in teleop["extra"]]
    assert [e["mark"] for e in extras] == ["success", None]
    assert bool(teleop["success"].iloc[0]) is True

    ds = load_stock(root)
    frames = [ds[i] for i in range(len(ds))]
    eps = {e: [f for f in frames if int(f["episode_index"]) == e] for e in (1, 2)}
    src = {e: np.array([int(f[schema.CONTROL_SOURCE]) for f in eps[e]]) for e in eps}
    human = int(schema.ControlSource.HUMAN)
    # Episode 1: policy on steps 0-9, the person on 10-24 (the takeover tick acts already), policy again from 25.
    assert (src[1][:10] != human).all() and (src[1][10:25] == human).all() and (src[1][25:] != human).all()
    # Episode 2, the re-recorded repeat: its ticks start at 41 -> correction on steps 4-13.
    assert (src[2][4:14] == human).all() and (src[2][:4] != human).all() and (src[2][14:] != human).all()
    for e in eps:
        iv = np.array([bool(f[schema.INTERVENTION]) for f in eps[e]])
        seg = np.array([int(f[schema.SEGMENT]) for f in eps[e]])
        labeled = np.array([bool(f[schema.EXPERT_LABELED]) for f in eps[e]])
        np.testing.assert_array_equal(iv, src[e] == human)
        np.testing.assert_array_equal(labeled, src[e] == human)
        assert (seg[src[e] == human] == int(schema.Segment.CORRECTION)).all()
        proposals = np.stack([f[schema.POLICY_ACTION].numpy() for f in eps[e]])
        assert np.isfinite(proposals).all()  # the policy's proposal is kept, also while the person acts
    assert int(teleop["n_interventions"].iloc[0]) == 1 and int(teleop["n_expert_labels"].iloc[0]) == 15

    executed = np.stack([f[schema.EXECUTED_ACTION].numpy() for f in eps[1]])
    # The correction moved the left gripper's opening down (closing) and the arm: the labels are the person's.
    assert executed[24, 6] < executed[10, 6]
    step = np.abs(np.diff(executed, axis=0)).max(axis=1)
    assert step[9] < 0.02, f"jump at takeover: {step[9]:.4f}"  # executed[10] - executed[9]
    proposal_gap = np.abs(np.stack([f[schema.POLICY_ACTION].numpy() for f in eps[1]])[25] - executed[24]).max()
    assert step[24] <= proposal_gap / 5 + 1e-4, f"jump at hand-back: {step[24]:.4f} of a gap {proposal_gap:.4f}"
    assert verify_ok(root)


def test_a_session_ends_the_episode_when_an_object_leaves_reach(checkpoint, tmp_path, monkeypatch):
    """The cube sent sliding off the table after reset (a real push): the episode is saved up to the state before it
    left the arms' reach, as a failure flagged `out_of_reach`, as the loop's rollouts end."""
    from lerobot_dagger.config import SceneSettings
    from lerobot_dagger.envs.aloha.tasks import objects_within_reach

    root = tmp_path / "ds"
    assert cli.main(["record-demos", f"--root={root}", "--episodes=1", f"--scene.episode_length={LENGTH}"]) == 0
    make_env = SceneSettings.make_env
    monkeypatch.setattr(SceneSettings, "make_env", lambda self: CubePushedOffTable(make_env(self)))
    assert _teleop(root, checkpoint, [], tmp_path, "--episodes=1") == 0
    episode = read_episode_table(root).iloc[-1]
    assert json.loads(episode["extra"]).get("out_of_reach") is True and not bool(episode["success"])
    assert 0 < int(episode["length"]) < LENGTH
    states = data_frames(root).query(f"episode_index == {int(episode['episode_index'])}")[schema.OBS_ENV_STATE]
    assert len(states) == int(episode["length"]) and all(objects_within_reach(s) for s in states)


def verify_ok(root: Path) -> bool:
    from lerobot_dagger.integrity import verify

    return verify(root).ok


def test_discard_and_stop_leave_nothing_of_the_episode(checkpoint, tmp_path):
    root = tmp_path / "ds"
    assert cli.main(["record-demos", f"--root={root}", "--episodes=1", f"--scene.episode_length={LENGTH}"]) == 0
    before = read_episode_table(root)
    events = [{"step": 5, "event": "correct"}, {"step": 6, "move": [0, 1, 0], "steps": 5}, {"step": 12,
              "event": "discard"}, {"step": 20, "event": "stop"}]
    assert _teleop(root, checkpoint, events, tmp_path, "--episodes=3") == 0
    after = read_episode_table(root)
    assert after.equals(before) and load_stock(root).num_episodes == 1


def test_a_person_corrects_into_a_dataset_stock_lerobot_recorded(checkpoint, tmp_path):
    """The stock dataset's episodes are backfilled in place (values unchanged) and the session appends round 1."""
    root = foreign_dataset(tmp_path / "stock", n_eps=1, length=10)
    before = data_frames(root)
    events = [{"step": 5, "event": "correct"}, {"step": 6, "move": [0, 0, 1], "steps": 5}, {"step": 15,
              "event": "correct"}]
    assert _teleop(root, checkpoint, events, tmp_path, "--episodes=1") == 0
    table = read_episode_table(root)
    assert table["strategy"].tolist() == ["imported", "teleop"] and table["dagger_round"].tolist() == [0, 1]
    after = data_frames(root)
    for key in before.columns:
        np.testing.assert_array_equal(np.stack(after[key][:10]), np.stack(before[key]))
    human = after[after["control_source"] == int(schema.ControlSource.HUMAN)]
    assert len(human) >= 10 and human["intervention"].all()


def test_the_teleop_command_refuses_what_it_cannot_do_before_writing(checkpoint, tmp_path, capsys):
    root = tmp_path / "never"
    assert cli.main(["teleop", f"--root={root}", f"--checkpoint={checkpoint}", "--teleop.device=spacemouse"]) == 2
    err = capsys.readouterr().err
    if importlib.util.find_spec("pyspacemouse") is None:
        assert "pyspacemouse" in err and 'pip install "lerobot-dagger[teleop]"' in err
    assert not root.exists()
    assert cli.main(["teleop", f"--root={root}", f"--checkpoint={checkpoint}", "--teleop.device=joystick"]) == 2
    assert "teleop.device='joystick'" in capsys.readouterr().err
    assert cli.main(["teleop", f"--root={root}", f"--checkpoint={checkpoint}", "--scene.task=insertion",
                     "--teleop.device=scripted"]) == 2
    assert "does not fit the scene" in capsys.readouterr().err and not root.exists()


@pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed: no X server for the real viewer")
def test_the_viewer_window_opens_under_xvfb_and_gives_a_screenshot(tmp_path):
    """The session's viewer (MuJoCo's passive viewer, controls overlaid) on a real X server; the screen is grabbed
    from the X display."""
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", "1", "-screen", "0", "1024x768x24"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        display = ":" + xvfb.stdout.readline().strip()  # Xvfb picks a free display and says which once it is ready
        code = (
            "import os, time\nos.environ['MUJOCO_GL'] = 'glfw'\n"
            "from PIL import ImageGrab\n"
            "from lerobot_dagger.config import SceneSettings, TeleopSettings\n"
            "from lerobot_dagger.teleop.session import close_viewer, open_viewer\n"
            "env = SceneSettings(episode_length=5).make_env(); env.reset(seed=0)\n"
            "v = open_viewer(env, TeleopSettings(viewer='on'))\n"
            "for _ in range(20):\n    v.sync(); time.sleep(0.05)\n"
            f"ImageGrab.grab(xdisplay={display!r}).save({str(tmp_path / 'shot.png')!r}); close_viewer(v)\n"
        )
        res = subprocess.run([sys.executable, "-c", code], env=os.environ | {"DISPLAY": display}, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        from PIL import Image

        img = np.asarray(Image.open(tmp_path / "shot.png"))
        assert img.shape[:2] == (768, 1024) and img.std() > 5  # the scene and the overlay, not a blank screen
    finally:
        xvfb.kill()
        xvfb.wait()
