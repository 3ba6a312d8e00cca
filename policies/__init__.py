"""LeRobot policy types of lerobot-dagger, installed as `lerobot_dagger.policies`.

Importing this package registers the types with LeRobot (`PreTrainedConfig.register_subclass`), as
`--policy.discover_packages_path=lerobot_dagger.policies` does for stock `lerobot-train` / `lerobot-eval`:
  * `act_residual`: a residual correction head on a frozen ACT checkpoint (CR-DAgger);
  * `diffusion_residual`: the same on a frozen diffusion checkpoint.
"""

from lerobot_dagger.policies.act_residual import configuration_act_residual  # noqa: F401  (registers the type)
from lerobot_dagger.policies.diffusion_residual import configuration_diffusion_residual  # noqa: F401
