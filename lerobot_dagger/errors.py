"""The exceptions lerobot-dagger raises on bad input. Each subclasses the builtin a caller would expect."""


class DaggerError(Exception):
    """Base of every lerobot-dagger error."""


class ConfigError(DaggerError, ValueError):
    """A configuration value is invalid (the message names the field, the value and what is accepted)."""


class FrameValidationError(DaggerError, ValueError):
    """A frame handed to the recorder has a wrong key, shape, dtype or a non-finite value."""


class DatasetMismatchError(DaggerError, ValueError):
    """Datasets (or a dataset and a recorder) disagree on features, fps or robot type."""


class CheckpointNotFoundError(DaggerError, FileNotFoundError):
    """A policy checkpoint path does not exist or holds no pretrained model."""
