"""Hooks into LeRobot 0.6.1's trainer (`lerobot.scripts.lerobot_train.train`) for one call.

Why this injection point: ACT's `forward` has no per-sample reduction (so LeRobot's `sample_weighting` cannot be
used), the preprocessor's `batch_to_transition` drops custom columns such as `intervention` before
`policy.forward`, and the sampler is hard-coded in `train()`. The seams that need no fork of the trainer and no
custom policy are the names `train()` looks up in its own module namespace when it runs:
`make_train_eval_datasets`, `EpisodeAwareSampler`, `update_policy` and `make_pre_post_processors`.
`trainer_hooks` swaps them for the duration of one `train()` call and always restores them; it also keeps the
trainer's config dump out of the log.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import logging
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger(__name__)

_HOOK_LOCK = threading.Lock()
HOOKED_NAMES = ("make_train_eval_datasets", "EpisodeAwareSampler", "update_policy", "make_pre_post_processors")


@dataclass
class HookState:
    """What the hooks saw during one `train()` call: the dataset view, the sampler, every step's loss."""

    view: Any = None
    sampler: Any = None
    losses: list[float] = field(default_factory=list)


@contextlib.contextmanager
def trainer_hooks(
    make_view: Callable[[Any], Any],
    make_sampler: Callable[[Any, int, int, int], Any],
    add_processor_steps: Callable[[Any, Any, Any], None] | None = None,
) -> Iterator[HookState]:
    """Swap the trainer's dataset, sampler, update and processor factories for one `train()` call.

      * `make_train_eval_datasets(cfg)` → the stock function, its train dataset replaced by `make_view(dataset)`
        (the eval split, if any, stays stock);
      * `EpisodeAwareSampler(..., drop_n_first_frames=, drop_n_last_frames=, seed=)` →
        `make_sampler(view, drop_n_first_frames, drop_n_last_frames, seed)`;
      * `update_policy(...)` → the stock function, then the step's loss is recorded in the yielded state;
      * `make_pre_post_processors(...)` → the stock pipelines, then `add_processor_steps(pre, post, view)` if
        given (so every checkpoint `train()` saves carries the added steps).

    The originals are restored on exit, also on exceptions. Not re-entrant: concurrent training runs in one
    process would see each other's hooks, so a second entry raises.
    """
    import lerobot.scripts.lerobot_train as lt

    if not _HOOK_LOCK.acquire(blocking=False):
        raise RuntimeError("Another train_policy call is running in this process; runs cannot overlap")
    originals = {n: getattr(lt, n) for n in HOOKED_NAMES}
    state = HookState()

    def need_view(what: str):
        if state.view is None:
            raise RuntimeError(f"The trainer built its {what} before its dataset; lerobot_train changed")
        return state.view

    def make_train_eval_datasets(cfg):
        dataset, eval_dataset = originals["make_train_eval_datasets"](cfg)
        state.view = make_view(dataset)
        return state.view, eval_dataset

    def episode_aware_sampler(*args, drop_n_first_frames: int = 0, drop_n_last_frames: int = 0, seed: int = 0, **kw):
        state.sampler = make_sampler(need_view("sampler"), drop_n_first_frames, drop_n_last_frames, seed)
        return state.sampler

    def update_policy(train_metrics, *args, **kwargs):
        out = originals["update_policy"](train_metrics, *args, **kwargs)
        state.losses.append(float(out[0].loss.val))
        return out

    def make_pre_post_processors(*args, **kwargs):
        preprocessor, postprocessor = originals["make_pre_post_processors"](*args, **kwargs)
        if add_processor_steps is not None:
            add_processor_steps(preprocessor, postprocessor, need_view("processors"))
        return preprocessor, postprocessor

    quiet = _ConfigDumpFilter()
    try:
        lt.make_train_eval_datasets = make_train_eval_datasets
        lt.EpisodeAwareSampler = episode_aware_sampler
        lt.update_policy = update_policy
        lt.make_pre_post_processors = make_pre_post_processors
        logging.getLogger().addFilter(quiet)
        yield state
    finally:
        logging.getLogger().removeFilter(quiet)
        for n, fn in originals.items():
            setattr(lt, n, fn)
        _HOOK_LOCK.release()


class _ConfigDumpFilter(logging.Filter):
    """Drops the ~150-line config dump `train()` logs first (`logging.info(pformat(cfg.to_dict()))`); the caller
    writes the config to a file of the run instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.funcName == "train" and record.pathname.endswith("lerobot_train.py")
                    and isinstance(record.msg, str) and record.msg.startswith("{"))


@contextlib.contextmanager
def plain_argv() -> Iterator[None]:
    """`TrainPipelineConfig.validate()` re-reads `sys.argv` for `--policy.path` / `--config_path`: hide ours."""
    saved = sys.argv
    sys.argv = saved[:1] or ["lerobot-dagger"]
    try:
        yield
    finally:
        sys.argv = saved


@functools.cache
def video_backend() -> str:
    """"torchcodec" where it loads, else "pyav"; decided once per process.

    LeRobot's own default (`get_safe_default_video_backend`) decides the same but logs torchcodec's whole
    multi-line load error every time a dataset config or dataset is built, i.e. every round.
    """
    try:
        importlib.import_module("torchcodec")
        return "torchcodec"
    except (ImportError, OSError, RuntimeError):
        return "pyav"
