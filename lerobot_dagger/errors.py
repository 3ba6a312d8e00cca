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


class EpisodeNotFoundError(DaggerError, IndexError):
    """An episode index or round is not in a dataset (the message lists the ones that exist)."""


class MissingFeaturesError(DaggerError, ValueError):
    """A dataset lacks the features an operation needs (e.g. a plain LeRobot dataset without DAgger columns)."""


class MetricsError(DaggerError, ValueError):
    """A run's `metrics.jsonl` is missing, empty or has rows without the required fields."""


class DatasetNotFoundError(DaggerError, FileNotFoundError):
    """A dataset root does not exist or holds no finalized LeRobot dataset (meta/info.json, data/*.parquet)."""


class SimulationUnstableError(DaggerError, RuntimeError):
    """MuJoCo's integration diverged (bad accelerations): the simulation state after this step is meaningless."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a writing command; the message says what was saved (every committed episode is kept)."""
