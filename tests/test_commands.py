"""The `lerobot-dagger` commands as a user runs them: record-demos → train → collect → eval, info, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures import PLAIN_FEATURES, TINY_ACT_ARGS, env_episodes, plain_dataset, resumed_dataset

from lerobot_dagger import cli
from lerobot_dagger.dataset_lock import lock_path
from lerobot_dagger.errors import ConfigError
from lerobot_dagger.provenance import read_episode_table, round_table

BIN = Path(sys.executable).parent
TINY_ACT = ["--policy.type=act", *TINY_ACT_ARGS]


def _json_out(capsys) -> dict:
    out = capsys.readouterr().out
    return json.loads(out[out.index("{"):])


def test_record_train_collect_eval(tmp_path, capsys):
    root = tmp_path / "cube"
    scene = ["--scene.episode_length=15"]
    assert cli.main(["record-demos", f"--root={root}", "--episodes=2", "--seed=3", *scene]) == 0
    demos = _json_out(capsys)
    assert demos["episodes"] == 2 and demos["expert_labels"] == demos["frames"] == 30
    assert read_episode_table(root)["seed"].tolist() == [300000, 300001]

    assert cli.main(["train", f"--dataset_root={root}", f"--output_dir={tmp_path / 'run'}", *TINY_ACT,
                     "--train.steps=2", "--train.batch_size=4"]) == 0
    assert _json_out(capsys)["steps"] == 2

    # A training run folder is a checkpoint argument like its pretrained_model folder.
    assert cli.main(["collect", f"--root={root}", f"--checkpoint={tmp_path / 'run'}", "--strategy.type=dagger",
                     "--strategy.beta=0.5", "--episodes=2", *scene]) == 0
    collected = _json_out(capsys)
    assert collected["round"] == 1 and collected["episodes"] == 2 and collected["expert_labels"] == 30
    table = read_episode_table(root)
    assert round_table(table)["episodes"].tolist() == [2, 2]
    assert table.loc[table.dagger_round == 1, "strategy"].unique().tolist() == ["dagger"]
    assert table.loc[table.dagger_round == 1, "checkpoint_hash"].str.startswith("sha256:").all()

    result = tmp_path / "eval.json"
    assert cli.main(["eval", f"--checkpoint={tmp_path / 'run'}", "--eval.episodes=2", f"--output={result}",
                     *scene]) == 0
    printed = _json_out(capsys)
    assert printed == json.loads(result.read_text())
    assert printed["n_eval_episodes"] == 2 and 0 <= printed["success_ci_low"] <= printed["success_ci_high"] <= 1

    # ... and so are its checkpoint step folder and its pretrained_model folder, for every command alike.
    step = next((tmp_path / "run/checkpoints").glob("0*"))
    for form in (step, step / "pretrained_model"):
        assert cli.main(["eval", f"--checkpoint={form}", "--eval.episodes=2", *scene]) == 0
        assert _json_out(capsys)["success_rate"] == printed["success_rate"]
    assert cli.main(["train", f"--dataset_root={root}", f"--output_dir={tmp_path / 'warm'}", *TINY_ACT,
                     f"--init_from={step}", "--train.steps=1", "--train.batch_size=4"]) == 0
    assert _json_out(capsys)["steps"] == 1
    from lerobot_dagger.policies.act_residual.configuration_act_residual import ACTResidualConfig

    resolved = (step / "pretrained_model").resolve()
    for form in (tmp_path / "run", step, resolved):
        assert ACTResidualConfig(base_path=str(form)).base_path == str(resolved)


@pytest.mark.parametrize("argv, match", [
    (["record-demos", "--episodes=0"], "episodes=0 is invalid"),
    (["record-demos", "--episodes=-3"], "episodes=-3 is invalid"),
    (["record-demos", "--seed=-1"], "seed=-1 is invalid"),
    (["record-demos", "--round=-1"], "round=-1 is invalid"),
    (["record-demos", "--collection.num_envs=0"], "collection.num_envs=0 is invalid"),
    (["record-demos", "--collection.expert.noise_std=-0.1"], "expert.noise_std=-0.1 is invalid"),
    (["record-demos", "--demos.execution_noise_std=-1"], "execution_noise_std"),
    (["record-demos", "--scene.task=cube"], "Unknown task 'cube'"),
    (["record-demos", "--cost.trajectory_factor=0"], "cost.trajectory_factor=0"),
    (["collect", "--strategy.type=bc", "--episodes=0"], "episodes=0 is invalid"),
])
def test_bad_parameters_are_refused_before_anything_is_written(tmp_path, capsys, argv, match):
    """A user error: exit 2, one line naming the value (no traceback), and nothing created, not even a lock file."""
    root = tmp_path / "never"
    assert cli.main([*argv, f"--root={root}", "--scene.episode_length=12"]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not root.exists() and not lock_path(root).exists()
    with pytest.raises(ConfigError, match=match):  # --verbose: the exception itself, for the traceback
        cli.main([*argv, f"--root={root}", "--verbose"])


def test_collect_with_a_gated_strategy_needs_its_gate(tmp_path, capsys):
    root = plain_dataset(tmp_path / "ds", PLAIN_FEATURES, 1, np.random.default_rng(0), length=3)
    assert cli.main(["collect", f"--root={root}", "--checkpoint=ckpt", "--strategy.type=safe_dagger"]) == 2
    assert "needs --gate" in capsys.readouterr().err


def test_info_cli(tmp_path, capsys):
    root = resumed_dataset(tmp_path / "dagger", env_episodes(2))
    out = subprocess.run([str(BIN / "lerobot-dagger"), "info", str(root)],  # the console script, once
                         capture_output=True, text=True, check=True).stdout
    assert "3 episodes, 90 frames @ 50 fps" in out and "hg_dagger" in out
    assert cli.main(["info", str(root), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [(r["dagger_round"], r["episodes"], r["interventions"]) for r in doc["rounds"]] == [(1, 2, 2), (2, 1, 1)]
    assert cli.main(["info", str(tmp_path / "nothing")]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def test_unknown_command_suggests_one(capsys):
    assert cli.main(["colect"]) == 2
    assert "did you mean 'collect'" in capsys.readouterr().err


def test_camera_collection_is_quiet(tmp_path):
    """Recording a camera dataset prints the result, not the video encoder's banner or torchcodec's load error (a
    process of its own, as a user runs it: the encoder reads its log level once per process)."""
    env = {k: v for k, v in os.environ.items() if k != "SVT_LOG"}
    out = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-dagger"), "record-demos", f"--root={tmp_path / 'cam'}",
         "--episodes=1", "--scene.episode_length=5", "--scene.obs_type=pixels_agent_pos",
         "--scene.observation_height=24", "--scene.observation_width=32", "--collection.post_success_steps=0"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert '"episodes": 1' in out.stdout
    assert "Svt[" not in out.stderr and "torchcodec" not in out.stderr and "Traceback" not in out.stderr
