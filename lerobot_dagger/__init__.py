"""lerobot-dagger: interactive imitation learning (DAgger and its family) for LeRobot policies.

Importing the package is cheap: subpackages (`lerobot_dagger.envs`, `lerobot_dagger.policies`) register their
LeRobot / Gymnasium names when they are imported, not before.
"""

__version__ = "0.1.0"
