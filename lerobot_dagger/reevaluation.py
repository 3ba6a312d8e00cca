"""Re-evaluation of a finished run's round checkpoints on more held-out seeds (the benchmarks' and the study's numbers).

A run evaluates each round on its own `eval.episodes` (a few dozen on CPU); comparisons between strategies need every
round's checkpoint on the same, larger set of held-out seeds (`evaluate.eval_seeds(seed, n)`: one set per seed,
whatever the strategy). The evaluations are cached in the run's folder, one line per checkpoint appended as each
finishes, so a killed benchmark keeps what it evaluated, a rerun evaluates only what is missing, and the cache goes
with the run when the run is deleted.
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_dagger.config import EvalSettings, SceneSettings
from lerobot_dagger.evaluate import evaluate
from lerobot_dagger.loop import read_progress


def reevaluation_cache(run_dir: Path, episodes: int) -> Path:
    """`<run_dir>/reeval_<episodes>.jsonl`: one `{"checkpoint": path, **EvalResult.as_dict()}` line per checkpoint."""
    return Path(run_dir) / f"reeval_{episodes}.jsonl"


def reevaluate_run(run_dir: Path, scene: SceneSettings, settings: EvalSettings, *, seed: int) -> list[dict]:
    """Every completed round of the run in `run_dir`, in round order: its metrics row (`metrics.jsonl`) with the
    success fields of its checkpoint evaluated on `settings.episodes` held-out seeds of `seed`
    (`EvalResult.as_dict()`, Wilson 95% intervals) in place of the run's own, and `checkpoint`.

    `scene` is the run's (the task and episode length the policy is judged on); `settings.num_envs` changes only
    the speed (episodes depend on their seed alone)."""
    cache = reevaluation_cache(run_dir, settings.episodes)
    done = {r["checkpoint"]: r for r in map(json.loads, cache.read_text().splitlines())} if cache.exists() else {}
    checkpoints = read_progress(Path(run_dir))["checkpoints"]
    rows = []
    metrics = map(json.loads, (Path(run_dir) / "metrics.jsonl").read_text().splitlines())
    for m in sorted(metrics, key=lambda m: m["round"]):
        checkpoint = checkpoints[str(m["round"])]
        if checkpoint not in done:
            ev = evaluate(checkpoint, scene, settings, seed=seed, progress=False)
            done[checkpoint] = {"checkpoint": checkpoint, **ev.as_dict()}
            with cache.open("a") as f:
                f.write(json.dumps(done[checkpoint]) + "\n")
        rows.append(m | done[checkpoint])
    return rows
