"""The DAgger family: one registry of strategies (`--strategy.type=<name>`), one module each."""

from lerobot_dagger.strategies.base import (
    Decision,
    StepSignals,
    Strategy,
    StrategyConfig,
    make_strategy,
    register_strategy,
    strategy_from_spec,
)
from lerobot_dagger.strategies.bc import BCConfig
from lerobot_dagger.strategies.cr_dagger import CRDAggerConfig
from lerobot_dagger.strategies.dagger import DAggerConfig
from lerobot_dagger.strategies.ensemble_dagger import EnsembleDAggerConfig
from lerobot_dagger.strategies.gated import GatedConfig
from lerobot_dagger.strategies.hg_dagger import HGDAggerConfig
from lerobot_dagger.strategies.lazy_dagger import LazyDAggerConfig
from lerobot_dagger.strategies.lazy_dagger_query import LazyDAggerQueryConfig
from lerobot_dagger.strategies.queries import QueryConfig
from lerobot_dagger.strategies.safe_dagger import SafeDAggerConfig
from lerobot_dagger.strategies.stagger import StaggerConfig, WarmStaggerConfig
from lerobot_dagger.strategies.thrifty_dagger import ThriftyDAggerConfig

__all__ = [
    "BCConfig",
    "CRDAggerConfig",
    "DAggerConfig",
    "Decision",
    "EnsembleDAggerConfig",
    "GatedConfig",
    "HGDAggerConfig",
    "LazyDAggerConfig",
    "LazyDAggerQueryConfig",
    "QueryConfig",
    "SafeDAggerConfig",
    "StaggerConfig",
    "StepSignals",
    "Strategy",
    "StrategyConfig",
    "ThriftyDAggerConfig",
    "WarmStaggerConfig",
    "make_strategy",
    "register_strategy",
    "strategy_from_spec",
]
