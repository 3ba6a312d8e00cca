"""The DAgger family: one registry of strategies (`--strategy.type=<name>`), one module each."""

from lerobot_dagger.strategies.base import Decision, Strategy, StrategyConfig, make_strategy, register_strategy
from lerobot_dagger.strategies.bc import BCConfig
from lerobot_dagger.strategies.dagger import DAggerConfig
from lerobot_dagger.strategies.hg_dagger import HGDAggerConfig

__all__ = [
    "BCConfig",
    "DAggerConfig",
    "Decision",
    "HGDAggerConfig",
    "Strategy",
    "StrategyConfig",
    "make_strategy",
    "register_strategy",
]
