"""`PolicyRunner` with a policy that reads an observation window (diffusion's `n_obs_steps=2`): the windows it
keeps during an episode, the same windows built over dataset frames, and its actions against LeRobot's own."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures import tiny_diffusion, tiny_run_config

from lerobot_dagger.config import ExpertSettings, SceneSettings
from lerobot_dagger.loop import read_progress, run
from lerobot_dagger.policy_runner import PolicyRunner, window_rows


@pytest.fixture(scope="module")
def diffusion_checkpoint(tmp_path_factory) -> str:
    """A tiny diffusion policy (2 observation steps, 4 executed of 8) trained on 2 transfer-cube demos."""
    out = run(tiny_run_config(tmp_path_factory.mktemp("runner") / "run", rounds=0, policy=tiny_diffusion(),
                              eval_episodes=1))
    return read_progress(out)["checkpoints"]["0"]


def expert_observations(steps: int, seed: int = 4) -> list[dict]:
    """The env observations of the expert's first `steps` steps from `reset(seed)`."""
    env = SceneSettings(episode_length=steps + 1).make_env()
    expert = ExpertSettings().make("transfer_cube")
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        out.append(obs)
        obs, *_ = env.step(expert.act(env.unwrapped.get_state()))
    env.close()
    return out


def test_window_rows_repeat_each_episodes_first_frame():
    episode = np.array([0, 0, 0, 5, 5, 9])
    assert window_rows(episode, 2).tolist() == [[0, 0], [0, 1], [1, 2], [3, 3], [3, 4], [5, 5]]
    assert window_rows(episode, 3).tolist()[:3] == [[0, 0, 0], [0, 0, 1], [0, 1, 2]]
    assert window_rows(episode, 1).tolist() == [[i] for i in range(6)]


def test_actions_equal_lerobots_select_action_on_the_same_draws(diffusion_checkpoint):
    """The runner plans diffusion's chunks from its own window; LeRobot's select_action from its queues. On the same
    observations and torch draws the actions are the same."""
    import torch

    observations = expert_observations(10)
    runner = PolicyRunner(diffusion_checkpoint)
    torch.manual_seed(0)
    runner.reset()
    ours = np.stack([runner.act(o) for o in observations])
    torch.manual_seed(0)
    runner.policy.reset()
    stock = []
    with torch.inference_mode():
        for o in observations:
            batch = runner.preprocessor({k: torch.from_numpy(v) for k, v in runner.frames(o).items()})  # state only
            stock.append(runner.postprocessor(runner.policy.select_action(batch))[0].numpy())
    np.testing.assert_allclose(ours, np.stack(stock), rtol=0, atol=1e-6)
    assert np.abs(np.diff(ours, axis=0)).max() > 0  # the policy does act


def test_windows_during_an_episode_equal_those_built_over_its_frames(diffusion_checkpoint):
    """`window()` after each `act`, through a handover, equals `windows()` over the episode's recorded frames; a
    handover re-plans from the kept window, a single frame is refused."""
    observations = expert_observations(9)
    runner = PolicyRunner(diffusion_checkpoint)
    planned = []
    chunks = runner.chunks
    runner.chunks = lambda frames, **kw: (planned.append(True), chunks(frames, **kw))[1]
    runner.reset()
    online = []
    for t, o in enumerate(observations):
        if t == 6:
            runner.handover()
        runner.act(o)
        online.append(runner.window())
    assert len(planned) == 3  # steps 0 and 4 (4 actions a chunk), then 6, right after the handover
    frames = {k: np.concatenate([runner.frames(o)[k] for o in observations]) for k in runner.input_keys}
    offline = runner.windows(frames, np.zeros(len(observations), np.int64))
    for key in runner.input_keys:
        assert offline[key].shape == (9, 2, *frames[key].shape[1:])
        np.testing.assert_array_equal(np.concatenate([w[key] for w in online]), offline[key])
        np.testing.assert_array_equal(offline[key][0, 0], offline[key][0, 1])  # the first frame fills its window
        np.testing.assert_array_equal(offline[key][6, 0], frames[key][5])  # the handover kept the history
    assert runner.first_actions(offline).shape == (9, 14)
    with pytest.raises(ValueError, match=r"reads windows of 2 observations, expected \(B, 2, \.\.\.\)"):
        runner.first_actions(frames)
    with pytest.raises(ValueError, match="8 episode indices for inputs of \\[9\\] rows"):
        runner.windows(frames, np.zeros(8, np.int64))
