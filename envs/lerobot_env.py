"""LeRobot `EnvConfig` for these scenes, so LeRobot's own tools (`lerobot-eval`, `lerobot-train`'s sim eval) run them.

    lerobot-eval --policy.path=CKPT --env.type=aloha_dagger --env.task=TransferCube-v0 \
        --env.discover_packages_path=lerobot_dagger.envs ...

Unset, `--env.obs_type` (and the cameras and their size) follows the input features of the policy named by
`--policy.path` (LeRobot's parser gives every config that argument): "state" for a policy that reads
`observation.environment_state`, else "pixels_agent_pos" with its cameras.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGE, OBS_IMAGES, OBS_STATE

from lerobot_dagger.envs.registry import EPISODE_LENGTH, TASKS, task_for_lerobot
from lerobot_dagger.schema import ACTION_DIM


def observation_settings(input_features: dict[str, dict]) -> dict | None:
    """What a scene must observe for a policy with these `input_features` (a policy `config.json`'s, image shapes
    (C, H, W)): {"obs_type": "state"} when it reads `observation.environment_state`, else "pixels_agent_pos" with
    its `cameras`, `observation_height` and `observation_width`; None when it reads neither."""
    cams = {k.removeprefix(f"{OBS_IMAGES}."): v["shape"] for k, v in input_features.items()
            if k.startswith(f"{OBS_IMAGES}.")}
    if OBS_ENV_STATE in input_features:
        return {"obs_type": "state"}
    if not cams:
        return None
    (_, h, w), *_ = cams.values()
    return {"obs_type": "pixels_agent_pos", "cameras": list(cams), "observation_height": int(h),
            "observation_width": int(w)}


@EnvConfig.register_subclass("aloha_dagger")
@dataclass
class AlohaDaggerEnvConfig(EnvConfig):
    """The lerobot-dagger ALOHA scenes as a LeRobot env. `task` is a `TaskSpec.lerobot_task` of the registry
    ('TransferCube-v0', 'Insertion-v0')."""

    task: str | None = TASKS["transfer_cube"].lerobot_task
    fps: int = 50
    episode_length: int = EPISODE_LENGTH
    # 'state' | 'pixels' | 'pixels_agent_pos' (see lerobot_dagger.envs.aloha.env.AlohaEnv); unset: what the policy
    # of `--policy.path` reads (an error names this option when there is no such policy to read).
    obs_type: str | None = None
    # Cameras of the pixel observations (unset obs_type: the policy's).
    cameras: list[str] = field(default_factory=lambda: ["top"])
    # Image height / width of the pixel observations, px (unset obs_type: the policy's).
    observation_height: int = 480
    observation_width: int = 640
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        spec = task_for_lerobot(self.task)
        if self.obs_type is None:
            self._observe_as_the_policy()
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3))
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
        if self.obs_type == "state":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(ACTION_DIM,))
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(spec.env_state_dim,))
        elif self.obs_type == "pixels":
            for cam in self.cameras:
                self.features[cam] = image
                self.features_map[cam] = f"{OBS_IMAGE}.{cam}"
        elif self.obs_type == "pixels_agent_pos":
            self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(ACTION_DIM,))
            for cam in self.cameras:
                self.features[f"pixels/{cam}"] = image
                self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"
        else:
            raise ValueError(f"Unknown obs_type {self.obs_type!r}; expected 'state', 'pixels' or 'pixels_agent_pos'")

    def _observe_as_the_policy(self) -> None:
        """Set obs_type, cameras and image size from the input features of the `--policy.path` checkpoint."""
        from lerobot.configs import parser

        path = parser.get_path_arg("policy")
        config = Path(path) / "config.json" if path else None
        if config is None or not config.is_file():
            raise ValueError(
                "--env.obs_type is needed: 'state' for a policy that reads observation.environment_state, "
                "'pixels_agent_pos' for one that reads cameras (it follows the policy of --policy.path when that is "
                f"a local checkpoint folder; got {path!r})"
            )
        inputs = json.loads(config.read_text()).get("input_features") or {}
        settings = observation_settings(inputs)
        if settings is None:
            raise ValueError(f"--env.obs_type is needed: the policy at {path} reads neither "
                             f"{OBS_ENV_STATE} nor cameras (input features {sorted(inputs)})")
        for name, value in settings.items():
            setattr(self, name, value)

    @property
    def package_name(self) -> str:
        return "lerobot_dagger.envs"

    @property
    def gym_id(self) -> str:
        return task_for_lerobot(self.task).gym_id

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
