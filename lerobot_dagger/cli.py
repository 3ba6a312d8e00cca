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
    "teleop": (
        "lerobot_dagger.commands:teleop_main",
        "Correct a policy yourself: watch it act, take over (keyboard / gamepad / SpaceMouse), hand back",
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
    "merge": (
        "lerobot_dagger.dataset_tools:merge_main",
        "Merge LeRobot datasets (plain demo sets backfilled as imported) into a new one",
    ),
    "import": (
        "lerobot_dagger.dataset_tools:import_main",
        "Convert a lerobot-rollout DAgger dataset (intervention frames = corrections) into a new one",
    ),
    "verify": (
        "lerobot_dagger.integrity:main",
        "Check a dataset's files, counts and indices (exit 0 consistent, 3 repairable, 4 corrupt)",
    ),
    "repair": (
        "lerobot_dagger.recovery:main",
        "Roll a dataset back to its committed episodes, rebuild info.json / stats.json (--drop-corrupt)",
    ),
    "plot": ("lerobot_dagger.plots:main", "Plot metrics.jsonl of one or more runs to a PNG"),
    "rollout": ("lerobot_dagger.smoke:main", "Smoke test: roll out both scenes for a few steps and save PNG frames"),
}


def _usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    lines = ["usage: lerobot-dagger <command> [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    lines += ["", "Run `lerobot-dagger <command> --help` for the options of a command; `--verbose` shows the",
              "traceback of an error. Exit codes: 0 done, 2 bad input, 130 interrupted (verify: 3 repairable,",
              "4 corrupt)."]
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
    # SVT-AV1 (LeRobot's default video encoder) prints ~20 info lines per encoded episode; its errors still show.
    os.environ.setdefault("SVT_LOG", "1")
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # LeRobot plugins (policies, envs, ...) installed beside this one
    module, func = SUBCOMMANDS[name][0].split(":")
    verbose = "--verbose" in rest
    # Subcommands parse sys.argv themselves (draccus' parser.wrap reads it), so present them their own argv.
    sys.argv = [f"lerobot-dagger {name}", *(a for a in rest if a != "--verbose")]
    from lerobot_dagger.errors import DaggerError, Interrupted

    try:
        result = getattr(importlib.import_module(module), func)()
    except (DaggerError, FileExistsError, FileNotFoundError) as e:
        # A user error (bad value, wrong dataset, a dataset in use): one line, no traceback unless --verbose.
        if verbose:
            raise
        print(f"lerobot-dagger {name}: error: {_one_line(e)}", file=sys.stderr)
        print("(run again with --verbose for the traceback)", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as e:
        saved = f" {e}" if isinstance(e, Interrupted) else ""
        print(f"\nlerobot-dagger {name}: interrupted.{saved}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return int(result or 0)


#: Exit codes: a user error (bad config, unusable dataset or checkpoint), and Ctrl-C (128 + SIGINT).
EXIT_USER_ERROR, EXIT_INTERRUPTED = 2, 130


def _one_line(e: BaseException) -> str:
    """The error's message; multi-line messages (verification reports) are kept, indented after the first line."""
    text = str(e) or type(e).__name__
    first, *rest = text.splitlines()
    return "\n".join([first, *(f"  {line}" for line in rest)])


if __name__ == "__main__":
    sys.exit(main())
