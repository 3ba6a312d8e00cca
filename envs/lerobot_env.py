"""LeRobot `EnvConfig` for these scenes, so LeRobot's own tools (`lerobot-eval`, `lerobot-train`'s sim eval) run them.

    lerobot-eval --env.type=aloha_dagger --env.task=TransferCube-v0 --env.discover_packages_path=lerobot_dagger.envs ...
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_IMAGES, OBS_STATE

#: `--env.task` value → our task name.
LEROBOT_TASKS = {"TransferCube-v0": "transfer_cube", "Insertion-v0": "insertion"}
ENV_STATE_DIM = {"transfer_cube": 7, "insertion": 14}


@EnvConfig.register_subclass("aloha_dagger")
@dataclass
class AlohaDaggerEnvConfig(EnvConfig):
    """The lerobot-dagger ALOHA scenes as a LeRobot env. `task` is 'TransferCube-v0' or 'Insertion-v0'."""

    task: str | None = "TransferCube-v0"
    fps: int = 50
    episode_length: int = 400
    # 'state' | 'pixels' | 'pixels_agent_pos' (see lerobot_dagger.envs.aloha.env.AlohaEnv)
    obs_type: str = "pixels_agent_pos"
    cameras: list[str] = field(default_factory=lambda: ["top"])
    observation_height: int = 480
    observation_width: int = 640
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(14,))}
    )
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        if self.task not in LEROBOT_TASKS:
            raise ValueError(f"Unknown --env.task {self.task!r}; expected one of {sorted(LEROBOT_TASKS)}")
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3))
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
        if self.obs_type == "state":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
            dim = ENV_STATE_DIM[LEROBOT_TASKS[self.task]]
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(dim,))
        elif self.obs_type == "pixels":
            for cam in self.cameras:
                self.features[cam] = image
                self.features_map[cam] = f"{OBS_IMAGE}.{cam}"
        elif self.obs_type == "pixels_agent_pos":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
            for cam in self.cameras:
                self.features[f"pixels/{cam}"] = image
                self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        else:
            raise ValueError(f"Unknown obs_type {self.obs_type!r}; expected 'state', 'pixels' or 'pixels_agent_pos'")

    @property
    def package_name(self) -> str:
        return "lerobot_dagger.envs"

    @property
    def gym_id(self) -> str:
        return f"lerobot_dagger/{self.task}"

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "cameras": tuple(self.cameras),
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
        }
