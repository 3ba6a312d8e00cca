"""The `lerobot-dagger` console script: a thin dispatcher over subcommands that live in the library.

Each subcommand is `module:function`, imported only when it runs (so `--help` stays fast). The function parses
its own arguments (draccus via `lerobot.configs.parser.wrap()` for config-driven commands, argparse for the small
inspection commands) from `sys.argv`.
"""

from __future__ import annotations

import importlib
import os
import sys

#: name → (module:function, one-line help). One line here per subcommand.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": (
        "lerobot_dagger.commands:run_main",
        "Run the DAgger loop: demos, then rounds of collect / retrain / evaluate",
    ),
    "record-demos": (
        "lerobot_dagger.commands:record_demos_main",
        "Record expert demonstrations into a LeRobot dataset",
    ),
    "collect": (
        "lerobot_dagger.commands:collect_main",
        "Collect one round of corrections with a policy and a strategy",
    ),
    "train": (
        "lerobot_dagger.commands:train_main",
        "Retrain ACT / diffusion on chosen rounds of a DAgger dataset (LeRobot trainer)",
    ),
    "eval": ("lerobot_dagger.commands:eval_main", "Success rate (Wilson 95%) of a checkpoint on held-out seeds"),
    "info": (
        "lerobot_dagger.info:main",
        "Per-round table of a DAgger dataset (episodes, frames, labels, interventions, success)",
    ),
    "viz": (
        "lerobot_dagger.dataset_view:main",
        "Show a dataset episode / round in rerun (interventions, gate, overlays)",
    ),
    "plot": ("lerobot_dagger.plots:main", "Plot metrics.jsonl of one or more runs to a PNG"),
    "rollout": ("lerobot_dagger.smoke:main", "Smoke test: roll out both scenes for a few steps and save PNG frames"),
}


def _usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: lerobot-dagger <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    lines += ["", "Run `lerobot-dagger <command> --help` for the options of a command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        import difflib

        hint = difflib.get_close_matches(name, SUBCOMMANDS, n=1)
        print(
            f"lerobot-dagger: unknown command {name!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""),
            file=sys.stderr,
        )
        print(_usage(), file=sys.stderr)
        return 2
    if not os.environ.get("DISPLAY"):
        # Headless: MuJoCo's EGL backend renders offscreen; it must be chosen before mujoco is imported.
        os.environ.setdefault("MUJOCO_GL", "egl")
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # LeRobot plugins (policies, envs, ...) installed beside this one
    module, func = SUBCOMMANDS[name][0].split(":")
    # Subcommands parse sys.argv themselves (draccus' parser.wrap reads it), so present them their own argv.
    sys.argv = [f"lerobot-dagger {name}", *rest]
    result = getattr(importlib.import_module(module), func)()
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
