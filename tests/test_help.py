"""`--help` of every command: each option has a description (draccus reads the field comments), and the commands
with a strategy list every strategy's options."""

from __future__ import annotations

import contextlib
import io
import re

import pytest

from lerobot_dagger import cli
from lerobot_dagger.strategies import StrategyConfig

DRACCUS_COMMANDS = ("run", "record-demos", "collect", "teleop", "train", "eval")


def _help(args: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_:
        cli.main([*args, "--help"])
    assert exit_.value.code in (0, None)
    return out.getvalue()


def _undescribed(text: str) -> list[str]:
    """Options of an argparse help text whose description is empty (or only its default)."""
    entries, current = [], None
    for line in text.splitlines():
        m = re.match(r"^  (--[\w.]+)(?: \S+)?(?:\s{2,}(.*))?$", line)
        if m:
            current = [m.group(1), m.group(2) or ""]
            entries.append(current)
        elif current is not None and line.startswith(" " * 10) and line.strip():
            current[1] += " " + line.strip()
        else:
            current = None
    return [name for name, desc in entries if not re.sub(r"\(default: .*\)", "", desc).strip()]


@pytest.mark.parametrize("command", DRACCUS_COMMANDS)
def test_every_option_has_a_description(command):
    text = _help([command])
    assert text.count("\n  --") > 5, text[:500]
    assert _undescribed(text) == []


@pytest.mark.parametrize("strategy", sorted(StrategyConfig.get_known_choices()))
def test_every_strategy_option_has_a_description(strategy):
    text = _help(["collect", f"--strategy.type={strategy}"])
    assert _undescribed(text) == []


def test_strategy_options_are_listed_without_a_strategy_type():
    text = _help(["collect"])
    for name in StrategyConfig.get_known_choices():
        assert re.search(rf"^  {name}: ", text, re.M), name
    assert "--strategy.tau_auto" in text and "--strategy.beta_min" in text
    assert "Strategies (" not in _help(["eval"])  # eval has no strategy
