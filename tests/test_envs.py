"""The ALOHA scenes: Gymnasium contract, parity with gym-aloha, determinism, snapshots, bad input, LeRobot plugin."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_dagger.envs import EPISODE_LENGTH, TASKS, AlohaDaggerEnvConfig, make_env, make_expert
from lerobot_dagger.envs.aloha.env import AlohaEnv
from lerobot_dagger.envs.aloha.scene import CAMERAS, load_model
from lerobot_dagger.envs.registry import GYM_ENTRY_POINT

TASK_NAMES = sorted(TASKS)
ENVS_DIR = Path(__file__).resolve().parents[1] / "envs"


def smooth_actions(env: AlohaEnv, n: int, seed: int, amplitude: float = 0.4) -> np.ndarray:
    """(n, 14) seeded smooth joint targets around the start pose, inside the action space."""
    rng = np.random.default_rng(seed)
    start = env.reset(seed=seed)[0]["agent_pos"] if env.obs_type != "pixels" else None
    phase = rng.uniform(0, 2 * np.pi, 14)
    freq = rng.uniform(0.5, 1.5, 14)
    t = np.arange(n)[:, None] * 0.02
    actions = start + amplitude * np.sin(2 * np.pi * freq * t + phase)
    actions[:, [6, 13]] = 0.5 + 0.45 * np.sin(2 * np.pi * freq[[6, 13]] * t + phase[[6, 13]])
    return np.clip(actions, env.action_space.low, env.action_space.high)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_check_env(task):
    env = gym.make(TASKS[task].gym_id, obs_type="pixels_agent_pos", observation_height=48, observation_width=64)
    check_env(env.unwrapped)
    env.close()
    check_env(gym.make(TASKS[task].gym_id, obs_type="state").unwrapped, skip_render_check=True)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_parity_with_gym_aloha(task):
    """Same initial state, same actions → qpos within 1e-6 of gym-aloha over 100 steps (in fact bit-identical);
    same reward stages."""
    from gym_aloha.env import AlohaEnv as GymAlohaEnv

    ref = GymAlohaEnv(task=task, obs_type="pixels_agent_pos")
    # Camera frames do not influence physics; skip rendering them to keep the test fast.
    ref._env.physics.render = lambda *args, **kwargs: np.zeros((480, 640, 3), np.uint8)
    ours = AlohaEnv(task=task, obs_type="state")
    actions = smooth_actions(ours, 100, seed=3)
    ref_obs, _ = ref.reset(seed=3)
    obs, _ = ours.reset(seed=3)
    np.testing.assert_array_equal(ours.data.qpos, ref._env.physics.data.qpos)
    np.testing.assert_allclose(obs["agent_pos"], ref_obs["agent_pos"], atol=1e-12)
    for t, action in enumerate(actions):
        ref_obs, ref_reward, *_ = ref.step(action.astype(np.float32))
        obs, reward, *_ = ours.step(action.astype(np.float32))
        err = np.abs(ours.data.qpos - ref._env.physics.data.qpos).max()
        assert err < 1e-6, f"step {t}: qpos differs from gym-aloha by {err}"
        # Same arithmetic as dm_control's stepping (and the gripper mapping in float32): bit-identical in fact.
        np.testing.assert_array_equal(ours.data.qpos, ref._env.physics.data.qpos)
        assert reward == ref_reward, f"step {t}: reward stage {reward} vs gym-aloha {ref_reward}"


@pytest.mark.parametrize("task", TASK_NAMES)
def test_seeded_reset_places_objects_like_gym_aloha(task):
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    env = make_env(task)
    for seed in (0, 1, 12345):
        obs, _ = env.reset(seed=seed)
        expected = sample_box_pose(seed) if task == "transfer_cube" else np.concatenate(sample_insertion_pose(seed))
        np.testing.assert_array_equal(obs["environment_state"], expected)


def test_determinism_same_seed_same_trajectory():
    def run(seed):
        env = make_env("transfer_cube")
        actions = smooth_actions(env.unwrapped, 60, seed=seed)
        first, _ = env.reset(seed=seed)
        traj = [first["agent_pos"]]
        for a in actions:
            traj.append(env.step(a)[0]["agent_pos"])
        later = [env.reset()[0]["environment_state"] for _ in range(3)]  # unseeded resets: env's own generator
        return np.array(traj), np.array(later)

    (traj_a, later_a), (traj_b, later_b) = run(7), run(7)
    np.testing.assert_array_equal(traj_a, traj_b)
    np.testing.assert_array_equal(later_a, later_b)
    assert not np.allclose(later_a[0], later_a[1]), "unseeded resets must draw new poses"
    traj_c, _ = run(8)
    assert not np.allclose(traj_a[0], traj_c[0]) or not np.allclose(traj_a, traj_c)


def test_two_envs_do_not_interfere():
    a, b = AlohaEnv("transfer_cube"), AlohaEnv("transfer_cube")
    obs_a, _ = a.reset(seed=1)
    b.reset(seed=2)
    a2 = AlohaEnv("transfer_cube")
    np.testing.assert_array_equal(a2.reset(seed=1)[0]["environment_state"], obs_a["environment_state"])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_get_set_state_is_bit_exact(task):
    env = AlohaEnv(task)
    actions = smooth_actions(env, 120, seed=5)
    env.reset(seed=5)
    for a in actions[:60]:
        env.step(a)
    snapshot = env.get_state()
    assert snapshot.step == 60 and snapshot.task == task
    first = [env.step(a)[0] for a in actions[60:]]

    other = AlohaEnv(task)  # a fresh env restores it too
    other.reset(seed=99)
    restored = other.set_state(snapshot)
    np.testing.assert_array_equal(restored["environment_state"], snapshot.environment_state)
    for a, obs in zip(actions[60:], first, strict=True):
        again = other.step(a)[0]
        for key in obs:
            np.testing.assert_array_equal(again[key], obs[key])
    assert other.get_state().step == 120
    with pytest.raises(ValueError):  # snapshots are read-only: restoring never aliases live data
        snapshot.qpos[0] = 1.0


@pytest.mark.parametrize("task", TASK_NAMES)
def test_scene_compiles_and_steps_without_warnings(task):
    # Random control as a random walk of joint targets: independent uniform targets over the whole range every
    # 20 ms ask the 1600-kp position servos for impossible jumps (gym-aloha's dm_control raises there too).
    env = AlohaEnv(task)
    rng = np.random.default_rng(0)
    action = env.reset(seed=0)[0]["agent_pos"]
    for _ in range(200):
        action = np.clip(action + rng.normal(0, 0.05, 14), env.action_space.low, env.action_space.high)
        env.step(action)
    assert all(env.data.warning[w].number == 0 for w in range(len(mujoco.mjtWarning.__members__) - 1))
    assert load_model(TASKS[task].mjcf).nu == 16


def test_pixel_observations_and_all_cameras():
    env = make_env("insertion", obs_type="pixels_agent_pos", cameras=list(CAMERAS), observation_height=60,
                   observation_width=80)
    obs, _ = env.reset(seed=0)
    assert set(obs["pixels"]) == set(CAMERAS)
    for frame in obs["pixels"].values():
        assert frame.shape == (60, 80, 3) and frame.dtype == np.uint8 and frame.std() > 0
    assert env.observation_space.contains(obs)
    flat = make_env("transfer_cube", obs_type="pixels", observation_height=48, observation_width=64)
    obs, _ = flat.reset(seed=0)
    assert set(obs) == {"top"}  # gym-aloha's layout for obs_type="pixels"


def test_explicit_object_placement_and_info():
    env = make_env("transfer_cube")
    pose = np.array([0.05, 0.45, 0.05, 1, 0, 0, 0])
    obs, info = env.reset(options={"environment_state": pose})
    np.testing.assert_allclose(obs["environment_state"], pose)
    assert info == {"is_success": False, "reward_stage": 0}


def test_bad_input_errors():
    with pytest.raises(ValueError, match="Unknown task 'transfer_cub'.*transfer_cube"):
        make_env("transfer_cub")
    with pytest.raises(ValueError, match="Unknown obs_type 'rgb'"):
        make_env("transfer_cube", obs_type="rgb")
    with pytest.raises(ValueError, match="Unknown camera.*'wrist'"):
        make_env("transfer_cube", obs_type="pixels", cameras=["wrist"])
    env = make_env("transfer_cube")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(14,\), got \(7,\)"):
        env.step(np.zeros(7))
    bad = env.unwrapped.action_space.sample()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite values at indices \\[3\\]"):
        env.step(bad)
    with pytest.raises(ValueError, match="environment_state .* 7 finite values"):
        env.reset(options={"environment_state": np.zeros(3)})
    with pytest.raises(ValueError, match="Unknown reset option"):
        env.reset(options={"box_pose": np.zeros(7)})
    strict = make_env("transfer_cube", out_of_range="error")
    strict.reset(seed=0)
    too_far = strict.unwrapped.action_space.high.astype(np.float64) + 0.5
    with pytest.raises(ValueError, match="out of range at indices"):
        strict.step(too_far)
    clipped = make_env("transfer_cube")  # default: documented clip to the real limits
    clipped.reset(seed=0)
    clipped.step(too_far)
    assert np.all(clipped.unwrapped.data.ctrl[:6] <= clipped.unwrapped.model.actuator_ctrlrange[:6, 1] + 1e-6)
    other = AlohaEnv("insertion")
    other.reset(seed=0)
    with pytest.raises(ValueError, match="task 'insertion'.*'transfer_cube'"):
        env.unwrapped.set_state(other.get_state())


def test_action_space_states_real_limits():
    env = AlohaEnv("transfer_cube")
    ranges = env.model.actuator_ctrlrange
    np.testing.assert_allclose(env.action_space.low[:6], ranges[:6, 0], rtol=1e-6)
    np.testing.assert_allclose(env.action_space.high[7:13], ranges[8:14, 1], rtol=1e-6)
    assert 0.0 < env.action_space.low[6] < 0.1 and 0.9 < env.action_space.high[13] < 1.0


def test_lerobot_env_config_is_registered_and_makes_envs():
    """`--env.type=aloha_dagger --env.discover_packages_path=lerobot_dagger.envs` resolves in LeRobot's parser."""
    code = (
        "import sys\n"
        "from dataclasses import dataclass\n"
        "from lerobot.configs import parser\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert 'aloha_dagger' not in EnvConfig.get_known_choices()\n"
        "@dataclass\n"
        "class Cfg:\n"
        "    env: EnvConfig\n"
        "@parser.wrap()\n"
        "def main(cfg: Cfg):\n"
        "    from lerobot.envs.factory import make_env\n"
        "    vec = make_env(cfg.env, n_envs=2)['aloha_dagger'][0]\n"
        "    obs, _ = vec.reset(seed=[0, 1])\n"
        "    assert obs['environment_state'].shape == (2, 14), obs['environment_state'].shape\n"
        "    print(type(cfg.env).__name__, cfg.env.gym_id)\n"
        "sys.argv = ['prog', '--env.type=aloha_dagger', '--env.discover_packages_path=lerobot_dagger.envs',\n"
        "            '--env.task=Insertion-v0', '--env.obs_type=state']\n"
        "main()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "AlohaDaggerEnvConfig lerobot_dagger/Insertion-v0" in out.stdout


def test_lerobot_env_config_observes_what_the_policy_reads(tmp_path, monkeypatch):
    """Unset, `--env.obs_type` follows the input features of `--policy.path`'s checkpoint, else asks for itself."""
    import json

    monkeypatch.setattr(sys, "argv", ["lerobot-eval"])
    with pytest.raises(ValueError, match="--env.obs_type is needed"):
        AlohaDaggerEnvConfig()
    policy = tmp_path / "pretrained_model"
    policy.mkdir()
    features = {"observation.state": {"type": "STATE", "shape": [14]},
                "observation.images.top": {"type": "VISUAL", "shape": [3, 96, 128]}}
    (policy / "config.json").write_text(json.dumps({"type": "act", "input_features": features}))
    monkeypatch.setattr(sys, "argv", ["lerobot-eval", f"--policy.path={policy}"])
    config = AlohaDaggerEnvConfig()
    assert (config.obs_type, config.cameras, config.observation_height, config.observation_width) == (
        "pixels_agent_pos", ["top"], 96, 128)
    features["observation.environment_state"] = {"type": "ENV", "shape": [7]}
    (policy / "config.json").write_text(json.dumps({"type": "act", "input_features": features}))
    assert AlohaDaggerEnvConfig().obs_type == "state"
    assert AlohaDaggerEnvConfig(obs_type="pixels").obs_type == "pixels"  # given, it is kept


def test_every_task_table_is_derived_from_the_registry():
    """Gym ids, the LeRobot EnvConfig's tasks and feature sizes, the env's task, the expert classes: all from TASKS."""
    registered = {env_id: spec for env_id, spec in gym.registry.items() if spec.entry_point == GYM_ENTRY_POINT}
    assert set(registered) == {spec.gym_id for spec in TASKS.values()}
    assert {i for i in gym.registry if i.startswith("lerobot_dagger/")} == set(registered)
    lerobot_tasks = sorted(spec.lerobot_task for spec in TASKS.values())
    for name, spec in TASKS.items():
        assert spec.name == name
        assert registered[spec.gym_id].kwargs == {"task": name}
        assert registered[spec.gym_id].max_episode_steps == EPISODE_LENGTH
        config = AlohaDaggerEnvConfig(task=spec.lerobot_task, obs_type="state")
        assert config.gym_id == spec.gym_id
        assert config.features["environment_state"].shape == (spec.env_state_dim,)
        for not_a_lerobot_task in (name, spec.gym_id):
            with pytest.raises(ValueError, match=re.escape(f"expected one of {lerobot_tasks}")):
                AlohaDaggerEnvConfig(task=not_a_lerobot_task)
        env = make_env(name)
        assert env.unwrapped.task is spec
        assert env.observation_space["environment_state"].shape == (spec.env_state_dim,)
        assert env.reset(seed=0)[0]["environment_state"].shape == (spec.env_state_dim,)
        expert = make_expert(name)
        assert isinstance(expert, spec.expert) and expert.task is spec
        env.close()
    # The dataset task strings are part of the recorded datasets: they never change.
    assert {name: spec.instruction for name, spec in TASKS.items()} == {
        "transfer_cube": "Transfer the cube from the right gripper to the left",
        "insertion": "Insert the peg into the socket",
    }


def _envs_imports() -> dict[str, list[tuple[str, list[str]]]]:
    """Module name → (imported module, imported names) of every import statement of `envs/`, including imports
    inside functions, except those under `if TYPE_CHECKING:`."""
    modules = {}
    for path in sorted(ENVS_DIR.rglob("*.py")):
        parts = path.relative_to(ENVS_DIR).with_suffix("").parts
        name = ".".join(("lerobot_dagger", "envs", *parts[: -1 if parts[-1] == "__init__" else None]))
        tree = ast.parse(path.read_text())
        skipped = {
            id(n)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
            for n in ast.walk(node)
        }
        imports = []
        for node in ast.walk(tree):
            if id(node) in skipped:
                continue
            if isinstance(node, ast.Import):
                imports += [(alias.name, []) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                assert node.level == 0, f"{name}: relative import"
                imports.append((node.module, [alias.name for alias in node.names]))
        modules[name] = imports
    return modules


def test_envs_modules_have_no_import_cycle_and_no_private_imports():
    modules = _envs_imports()
    graph = {}
    for name, imports in modules.items():
        edges = set()
        for module, names in imports:
            assert (
                not module.startswith("lerobot_dagger.")
                or module.startswith("lerobot_dagger.envs")
                or module in ("lerobot_dagger.schema", "lerobot_dagger.errors")
            ), f"{name} imports core module {module}"
            if module.startswith("lerobot_dagger."):
                private = [n for n in names if n.startswith("_")]
                assert not private, f"{name} imports private names {private} of {module}"
            for target in [f"{module}.{n}" for n in names if f"{module}.{n}" in modules] or [module]:
                if target in modules and target != name:
                    edges.add(target)
        graph[name] = edges
    assert "lerobot_dagger.envs.registry" in graph and "lerobot_dagger.envs.aloha.experts.base" in graph

    done, path = set(), []

    def visit(node):
        if node in path:
            raise AssertionError(f"import cycle: {' -> '.join(path[path.index(node) :] + [node])}")
        if node in done:
            return
        path.append(node)
        for target in sorted(graph[node]):
            visit(target)
        path.pop()
        done.add(node)

    for node in sorted(graph):
        visit(node)


def test_effort_observation_is_the_actuator_forces_in_the_agent_layout():
    from lerobot_dagger.envs import make_env

    plain = make_env("insertion", obs_type="state")
    assert "agent_effort" not in plain.reset(seed=0)[0]  # off by default: gym-aloha's observation keys
    env = make_env("insertion", obs_type="state", effort=True)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(obs["agent_pos"] + 0.05)
    force = env.unwrapped.data.actuator_force
    np.testing.assert_array_equal(obs["agent_effort"], np.concatenate([force[0:6], [force[6]], force[8:14],
                                                                       [force[14]]]))
    assert np.abs(obs["agent_effort"][:6]).max() > 1.0  # the arm pushes towards its new target
    assert env.observation_space["agent_effort"].shape == (14,)
