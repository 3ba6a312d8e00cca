"""The README's command blocks (`<!-- readme-commands: NAME -->`), run line by line exactly as written, at the sizes
they state, on a tiny run of the loop, a dataset stock LeRobot recorded and a lerobot-rollout DAgger dataset; so
the README cannot drift from what works."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures import PLAIN_FEATURES, foreign_dataset, plain_dataset, tiny_run_config

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def readme_commands(name: str) -> list[str]:
    """The command lines of the bash block after `<!-- readme-commands: name -->` in the README."""
    text = (REPO / "README.md").read_text()
    m = re.search(rf"<!-- readme-commands: {re.escape(name)} -->\s*```bash\n(.*?)```", text, re.S)
    assert m, f"README has no block {name!r}"
    return [line for line in m.group(1).splitlines() if line.strip() and not line.lstrip().startswith("#")]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, str]:
    from lerobot_dagger.loop import run

    base = tmp_path_factory.mktemp("readme")
    out = run(tiny_run_config(base / "run", rounds=0, eval_episodes=1))
    rollout = plain_dataset(base / "rollout", {**PLAIN_FEATURES, "intervention": {"dtype": "bool", "shape": (1,),
                                                                                   "names": None}},
                            1, np.random.default_rng(0), intervention=True)
    return {"DATASET": str(out / "dataset"), "CKPT": str(out / "train/round_00/checkpoints/last/pretrained_model"),
            "ROLLOUT": str(rollout), "BASE": str(base)}


def run_lines(lines: list[str], env_vars: dict[str, str]) -> None:
    env = {**os.environ, **env_vars, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}", "HF_HUB_OFFLINE": "1"}
    for line in lines:
        t0 = time.perf_counter()
        out = subprocess.run(["bash", "-c", line], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
        print(f"{time.perf_counter() - t0:6.1f} s  {line[:90]}")
        assert out.returncode == 0, f"README line failed:\n{line}\n{out.stderr[-3000:]}"


def test_the_stock_lerobot_commands_run_as_written(inputs):
    out = Path(inputs["BASE"]) / "stock_out"
    lines = readme_commands("stock")
    assert {line.split()[0] for line in lines} >= {"lerobot-dataset-viz", "lerobot-train", "lerobot-eval"}
    run_lines(lines, {**inputs, "OUT": str(out)})
    assert list((out / "viz").glob("*.rrd"))
    assert (out / "train/checkpoints/last/pretrained_model/model.safetensors").is_file()
    assert json.loads((out / "eval/eval_info.json").read_text())["overall"]["n_episodes"] == 1


def test_the_bring_your_own_dataset_commands_run_as_written(inputs, tmp_path):
    from lerobot_dagger.provenance import read_episode_table

    stock = foreign_dataset(tmp_path / "stock", n_eps=2, length=12)
    lines = readme_commands("own-dataset")
    run_lines(lines, {**inputs, "STOCK": str(stock), "OUT": str(tmp_path / "out")})
    table = read_episode_table(stock)
    assert table["strategy"].tolist() == ["imported", "imported", "bc", "bc", "hg_dagger", "hg_dagger"]
    merged = read_episode_table(tmp_path / "out/merged")
    assert len(merged) == len(table) + len(read_episode_table(inputs["DATASET"]))
    assert read_episode_table(tmp_path / "out/imported")["dagger_round"].tolist() == [1]
    shutil.rmtree(tmp_path / "out")


def test_the_residual_commands_run_as_written(inputs):
    """Stock `lerobot-train` trains the `act_residual` type on a frozen base (pinned by its file hashes), stock
    `lerobot-eval` runs its checkpoint in the plugin's scene."""
    from lerobot_dagger.policies.residual.base_checkpoint import file_hashes

    out = Path(inputs["BASE"]) / "residual_out"
    run_lines(readme_commands("residual"), {**inputs, "OUT": str(out), "STEPS": "2"})
    config = json.loads((out / "residual/checkpoints/last/pretrained_model/config.json").read_text())
    assert config["type"] == "act_residual" and config["base_path"] == str(Path(inputs["CKPT"]).resolve())
    assert config["base_files"] == file_hashes(inputs["CKPT"])
    assert json.loads((out / "residual_eval/eval_info.json").read_text())["overall"]["n_episodes"] == 1
