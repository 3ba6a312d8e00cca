"""Crash stress: kill real `lerobot-dagger record-demos` appends at random moments, verify, append again.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/crash_stress.py [--kills 50] [--races 5] [--seed 0] \
        [--out outputs/crash_stress]

Each kill: a `record-demos` process appends `--episodes` expert demonstrations to one shared dataset (1 or 2 env
processes, drawn per kill), is sent SIGKILL or SIGINT (drawn) at a uniform random moment in the first
`--window` seconds after its first episode was committed (so that the kill lands among its appends), and then the
dataset is checked with `integrity.verify` (what was left: consistent, repairable, corrupt). The next append (the
next kill's process) rolls it back itself. Before each kill, every committed episode's data file is hashed; at the
end each must still be there, byte for byte ("episodes lost", target 0), after a final clean append and `verify`.
Each race starts two appends at once: one must be refused (exit 2, naming the holder) or run after the other;
nothing may be lost. Prints kills survived, episodes lost, files rolled back, the verify outcomes and the exit codes
seen; writes the
rows to `<out>/crash_stress.jsonl`.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

ENV = os.environ | {"MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}


def committed_hashes(root: Path) -> dict[int, str]:
    """Committed episode → sha256 of its data rows (its data file), from the sidecar and meta rows."""
    from lerobot_dagger.integrity import episode_files, verify

    rep = verify(root)
    return {int(r["episode_index"]): hashlib.sha256(episode_files(root, rep.info, r)["data"].read_bytes()).hexdigest()
            for r in rep.rows}


def append_cmd(root: Path, seed: int, episodes: int, num_envs: int, length: int) -> list[str]:
    return [sys.executable, "-m", "lerobot_dagger.cli", "record-demos", f"--root={root}", f"--episodes={episodes}",
            f"--seed={seed}", f"--round={seed}", f"--collection.num_envs={num_envs}",
            f"--scene.episode_length={length}"]


def wait_for_lock(root: Path, pid: int, timeout: float) -> bool:
    from lerobot_dagger.dataset_lock import lock_path

    path, deadline = lock_path(root), time.time() + timeout
    while time.time() < deadline:
        try:
            if json.loads(path.read_text() or "{}").get("pid") == pid:
                return True
        except (OSError, json.JSONDecodeError):
            pass
        time.sleep(0.02)
    return False


def default_sigint() -> None:
    """In the child: Ctrl-C's default action (a shell's background jobs start with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_for_commit(root: Path, before: int, proc, timeout: float) -> bool:
    """Wait until the sidecar lists more than `before` episodes (or `proc` ended)."""
    from lerobot_dagger.provenance import read_sidecar_rows

    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if len(read_sidecar_rows(root) or []) > before:
                return True
        except Exception:  # noqa: BLE001,S110  (read while being replaced: try again)
            pass
        time.sleep(0.01)
    return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=50)
    ap.add_argument("--races", type=int, default=5, help="two concurrent appends, this many times")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per append")
    ap.add_argument("--length", type=int, default=80, help="episode length (steps)")
    ap.add_argument("--window", type=float, default=1.5,
                    help="kill within this many seconds of the append's first committed episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("outputs/crash_stress"))
    args = ap.parse_args()

    from lerobot_dagger.integrity import verify

    rng = np.random.default_rng(args.seed)
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    root = args.out / "dataset"
    rows, known = [], {}
    t_start = time.perf_counter()
    for k in tqdm(range(args.kills), desc="kills", unit="kill"):
        sig = [signal.SIGKILL, signal.SIGINT][int(rng.integers(2))]
        num_envs = int(rng.integers(1, 3))
        delay = float(rng.uniform(0, args.window))
        before = len(committed_hashes(root)) if root.exists() else 0
        proc = subprocess.Popen(append_cmd(root, k + 1, args.episodes, num_envs, args.length), env=ENV,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=default_sigint)
        locked = wait_for_lock(root, proc.pid, 120)
        started = wait_for_commit(root, before, proc, 120)  # the append is under way: its first episode committed
        time.sleep(delay)
        finished_first = proc.poll() is not None
        if not finished_first and sig == signal.SIGKILL:
            os.killpg(proc.pid, signal.SIGKILL)  # the whole group: env worker processes die too
        elif not finished_first:
            proc.send_signal(sig)
        err = proc.communicate(timeout=300)[1]
        if sig == signal.SIGINT:  # the workers ignore SIGINT; make sure none outlives its parent
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        rep = verify(root) if root.exists() else None
        now = committed_hashes(root) if rep is not None and not rep.corrupt else {}
        changed = [e for e, h in known.items() if now.get(e) != h]
        known |= now
        rows.append({"kill": k, "signal": signal.Signals(sig).name, "num_envs": num_envs, "delay_s": round(delay, 3),
                     "locked": locked, "started": started, "finished_before_kill": finished_first,
                     "returncode": proc.returncode, "saved_by_killed_append": len(now) - before,
                     "verify": None if rep is None else rep.exit_code,
                     "uncommitted_left": 0 if rep is None else len(rep.uncommitted),
                     "corrupt": [] if rep is None else rep.corrupt, "committed": len(now), "lost_or_changed": changed,
                     "traceback_on_sigint": sig == signal.SIGINT and "Traceback" in err})

    races = []
    for k in tqdm(range(args.races), desc="races", unit="race"):
        procs = [subprocess.Popen(append_cmd(root, 1000 + 2 * k + j, 2, 1, args.length), env=ENV,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for j in range(2)]
        outs = [(p.communicate(timeout=600)[1], p.returncode) for p in procs]
        now = committed_hashes(root)
        races.append({"race": k, "returncodes": [rc for _, rc in outs],
                      "refused_naming_holder": [rc == 2 and "being written by another process" in e for e, rc in outs],
                      "verify": verify(root).exit_code,
                      "lost_or_changed": [e for e, h in known.items() if now.get(e) != h]})
        known |= now

    final = subprocess.run(append_cmd(root, 9999, 1, 1, args.length), env=ENV, capture_output=True, text=True)
    rep = verify(root)
    now = committed_hashes(root)
    lost = sorted(e for e, h in known.items() if now.get(e) != h)
    with open(args.out / "crash_stress.jsonl", "w") as f:
        for r in rows + races:
            f.write(json.dumps(r) + "\n")

    kills = [r for r in rows if not r["finished_before_kill"]]
    print(f"crash stress: {args.kills} appends of {args.episodes} x {args.length}-step demos, killed within "
          f"{args.window} s of its first commit (seed {args.seed}), {args.races} races of two writers, "
          f"{os.cpu_count()} CPUs, {time.perf_counter() - t_start:.0f} s")
    print(f"  kills delivered: {len(kills)} ({Counter(r['signal'] for r in kills)}; "
          f"{Counter(r['num_envs'] for r in kills)} env processes); appends that finished first: "
          f"{len(rows) - len(kills)}")
    print(f"  verify right after each kill: {dict(Counter(r['verify'] for r in rows))} "
          f"(0 consistent, 3 repairable: rolled back by the next writer, 4 corrupt)")
    print(f"  uncommitted files left by kills (rolled back by the next append): "
          f"{sum(r['uncommitted_left'] for r in rows)}")
    saved = dict(sorted(Counter(r["saved_by_killed_append"] for r in rows).items()))
    print(f"  episodes the killed appends had committed (count: appends): {saved}")
    print(f"  exit codes: {dict(Counter(r['returncode'] for r in rows))} (130: SIGINT handled, -9: SIGKILL); "
          f"SIGINT tracebacks: "
          f"{sum(r['traceback_on_sigint'] for r in rows)}")
    print(f"  races: return codes {[r['returncodes'] for r in races]}, refused with the holder named: "
          f"{sum(sum(r['refused_naming_holder']) for r in races)}")
    print(f"  final append exit {final.returncode}; final verify {rep.exit_code}; committed episodes {len(now)}; "
          f"episodes lost or changed: {len(lost)} {lost}")
    print(f"  kills survived (dataset consistent or repairable, nothing committed lost): "
          f"{sum(1 for r in kills if r['verify'] in (0, 3) and not r['lost_or_changed'])}/{len(kills)}")


if __name__ == "__main__":
    main()
