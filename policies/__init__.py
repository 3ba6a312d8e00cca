"""LeRobot policy types of lerobot-dagger, installed as `lerobot_dagger.policies`."""
