"""Quality of the closed-loop scripted experts (issue 3): success from reset, recovery, label cost, action space.

What it measures, per task (real physics, no rendering, one process):

1. Success from reset: `env.reset(seed=s)` for s in [seed0, seed0 + N), the expert acts until `is_success` or
   400 steps.
2. Recovery: from off-distribution states, under every perturbation family of `--families` (each on every seed).
   For seed s (from reset(seed=s)), a perturbing policy runs for k steps (k and all noise from
   `np.random.default_rng(s)`), then the clean expert takes over with a fresh 400-step budget (also reported:
   success within the original episode, i.e. 400 - k steps). Families:
   - "noisy_expert": k ~ U{50..150}, expert actions plus N(0, 0.25 rad) noise on every dimension (the gripper
     noise in normalized units);
   - "random_targets": k ~ U{50..150}, random smooth joint targets (a plausible bad policy, not joint-limit
     slamming: every 25 steps a new waypoint uniform within 30% of the action range around the start pose,
     approached along a smooth cosine ramp from the previous one; gripper waypoints uniform in [0, 1]);
   - "early_noise": k ~ U{50..100} (1-2 s) from the first step, white noise N(0, 0.1 rad) on the expert's own
     actions.
   The perturbing policy's expert is the plain one (no options), whichever options the expert under test has, so
   every expert variant recovers from the same handed-over states (an expert variant that also perturbed would
   be measured on states of its own making).
   A handed-over state counts as unrecoverable, decided from that state alone, when an object is off the table or
   out of both arms' reach (`envs.aloha.tasks.objects_within_reach`, the rule the state queries skip by), or still
   flying, falling or sliding there (faster than FLIGHT_SPEED) and comes to rest out of reach (physics run on from a
   copy of the state with the arms holding their last command, until every object is slower than FLIGHT_SPEED or
   for SETTLE_STEPS at most), the perturbation made the physics unstable, or it drove the
   physics into a state no rigid robot can be in: an arm link sunk more than half-way (TABLE_SINK m) into the 3 cm
   table slab (MuJoCo's soft contacts let full-force position targets push wrists and fingers into and through the
   slab; past its middle the contact pushes the link on through rather than back out, and an arm hooked through the
   table has no physical way out), or a finger slide more than SLIDE_VIOLATION m outside its joint range (a finger
   pinned in the table, the joint limit violated). It counts as "already solved" when the task was already
   successful at hand-over. Recovery success is over the recoverable, unsolved states; the expert's success from the
   physically impossible states is printed separately for reference.
3. Label cost: wall time of every `expert.act(state)` call of part 1 (p50 / p95, ms).
4. Action space: every expert action of parts 1 and 2 is checked against `env.unwrapped.action_space`.

Usage:
    MUJOCO_GL=egl python benchmarks/expert_quality.py [--seeds 200] [--tasks transfer_cube insertion] \
        [--families noisy_expert random_targets early_noise] [--grasp-hysteresis] [--break-friction]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
from tqdm import tqdm

from lerobot_dagger.envs import EPISODE_LENGTH, TASKS, make_env, make_expert
from lerobot_dagger.envs.aloha.robot import N_ARM_QPOS, START_ARM_POSE
from lerobot_dagger.envs.aloha.tasks import objects_within_reach

#: Perturbation families (see the module docstring): steps range and expert-noise std (None: random targets).
FAMILIES = {"noisy_expert": ((50, 150), 0.25), "random_targets": ((50, 150), None), "early_noise": ((50, 100), 0.1)}
RANDOM_TARGET_FRACTION = 0.3
RANDOM_TARGET_PERIOD = 25
#: Depth (m) of table penetration by an arm link (half the slab), and of a finger-slide joint-limit
#: violation, beyond which a handed-over state is physically impossible (see the module docstring).
TABLE_SINK = 0.015
SLIDE_VIOLATION = 0.01
#: An object faster than FLIGHT_SPEED (m/s) at hand-over is still flying, falling or sliding (thrown by the
#: perturbation): whether it is in reach is decided where it comes to rest, run on in SETTLE_CHUNK control steps
#: with the arms holding their last command until every object is slower than FLIGHT_SPEED, for SETTLE_STEPS at most
#: (a copy of the physics; the episode itself is not touched). A socket tumbling along the table slides for 2 s.
FLIGHT_SPEED = 0.1
SETTLE_CHUNK = 10
SETTLE_STEPS = 250


def start_action() -> np.ndarray:
    """The 14-D action that holds the start pose (gripper normalized opening of the start finger slide)."""
    a = np.concatenate([START_ARM_POSE[0:6], [0.1], START_ARM_POSE[8:14], [0.1]])
    return a


def in_space(space, action) -> bool:
    return bool(space.contains(np.asarray(action, dtype=np.float32)))


def run_expert(env, expert, steps, times=None) -> tuple[bool, int, int]:
    """Expert acts until success or `steps`; returns (success, actions outside the action space, steps used)."""
    u = env.unwrapped
    outside = 0
    for t in range(steps):
        state = u.get_state()
        t0 = time.perf_counter()
        action = expert.act(state)
        if times is not None:
            times.append(time.perf_counter() - t0)
        outside += not in_space(u.action_space, action)
        _, _, _, _, info = env.step(action)
        if info["is_success"]:
            return True, outside, t + 1
    return False, outside, steps


def settled_qpos(env, n_objects: int) -> np.ndarray | None:
    """qpos where thrown objects come to rest (see FLIGHT_SPEED), from a copy of the physics; None when none of the
    `n_objects` objects is faster than FLIGHT_SPEED."""
    u = env.unwrapped

    def fastest(data) -> float:  # each object's free joint: 3 linear then 3 angular dofs, after the 16 arm dofs
        return max(np.linalg.norm(data.qvel[16 + 6 * i : 19 + 6 * i]) for i in range(n_objects))

    if fastest(u.data) <= FLIGHT_SPEED:
        return None
    data = mujoco.MjData(u.model)
    mujoco.mj_copyData(data, u.model, u.data)
    for _ in range(SETTLE_STEPS // SETTLE_CHUNK):
        mujoco.mj_step(u.model, data, SETTLE_CHUNK * u.n_substeps)
        if fastest(data) <= FLIGHT_SPEED:
            break
    return data.qpos.copy()


def physically_impossible(model, data) -> bool:
    """Whether an arm link is sunk deeper than TABLE_SINK into the table, or a finger slide is further than
    SLIDE_VIOLATION outside its joint range (see the module docstring)."""
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    for i in range(data.ncon):
        c = data.contact[i]
        if table in (c.geom1, c.geom2) and c.dist < -TABLE_SINK:
            other = c.geom2 if c.geom1 == table else c.geom1
            if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.geom_bodyid[other]).startswith("vx300s"):
                return True
    for slide in (6, 7, 14, 15):  # finger slide qpos = joint index (the arm joints come first)
        lo, hi = model.jnt_range[slide]
        if not lo - SLIDE_VIOLATION <= data.qpos[slide] <= hi + SLIDE_VIOLATION:
            return True
    return False


def perturb(env, perturber, seed: int, family: str) -> tuple[str, int]:
    """Run the perturbing policy of `family` (`perturber`: the expert whose actions the noise families perturb);
    returns (outcome, steps), outcome in {'ok', 'solved', 'unstable', 'out_of_reach', 'thrown', 'impossible'} (the
    last four: unrecoverable)."""
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    (lo_steps, hi_steps), noise_std = FAMILIES[family]
    steps = int(rng.integers(lo_steps, hi_steps + 1))
    low, high = u.action_space.low.astype(np.float64), u.action_space.high.astype(np.float64)
    center, half = start_action(), RANDOM_TARGET_FRACTION * (high - low) / 2
    previous = target = center
    info = {"is_success": False}
    try:
        for t in range(steps):
            if noise_std is not None:
                action = perturber.act(u.get_state()) + rng.normal(0.0, noise_std, size=14)
            else:
                phase = t % RANDOM_TARGET_PERIOD
                if phase == 0:
                    previous, target = target, center + rng.uniform(-half, half)
                    target[[6, 13]] = rng.uniform(0.0, 1.0, size=2)
                ramp = 0.5 - 0.5 * np.cos(np.pi * (phase + 1) / RANDOM_TARGET_PERIOD)
                action = previous + ramp * (target - previous)
            _, _, _, _, info = env.step(np.clip(action, low, high))
    except RuntimeError:  # unstable physics (the env raises on bad qacc)
        return "unstable", steps
    n_objects = u.task.env_state_dim // 7  # one free-joint pose (7 values) per object
    if not objects_within_reach(u.data.qpos[N_ARM_QPOS:]):
        return "out_of_reach", steps
    rest = settled_qpos(env, n_objects)
    if rest is not None and not objects_within_reach(rest[N_ARM_QPOS:]):
        return "thrown", steps
    if physically_impossible(u.model, u.data):
        return "impossible", steps
    if info["is_success"]:
        return "solved", steps
    return "ok", steps


def recovery(env, expert, perturber, seeds, family: str) -> dict:
    """Perturb (with `perturber`) then hand over to `expert` on every seed; counts of outcomes and recoveries."""
    out = {"outcomes": dict.fromkeys(("ok", "solved", "unstable", "out_of_reach", "thrown", "impossible"), 0),
           "recovered": 0, "recovered_in_episode": 0, "impossible_recovered": 0, "failed": [], "outside": 0}
    for s in tqdm(seeds, desc=f"recovery ({family})", leave=False):
        env.reset(seed=s)
        outcome, steps = perturb(env, perturber, s, family)
        out["outcomes"][outcome] += 1
        if outcome not in ("ok", "impossible"):
            continue
        ok, n_outside, used = run_expert(env, expert, EPISODE_LENGTH)
        out["outside"] += n_outside
        if outcome == "impossible":  # not counted, but reported: how the expert fares there anyway
            out["impossible_recovered"] += ok
            continue
        out["recovered"] += ok
        out["recovered_in_episode"] += ok and steps + used <= EPISODE_LENGTH
        if not ok:
            out["failed"].append(s)
    return out


def report(family: str, r: dict, n: int) -> None:
    o = r["outcomes"]
    rec_n = o["ok"]
    unrecoverable = o["unstable"] + o["out_of_reach"] + o["thrown"] + o["impossible"]
    pct = 100 * r["recovered"] / max(rec_n, 1)
    print(f"  recovery ({family}): {r['recovered']}/{rec_n} = {pct:.1f}% of recoverable states with a fresh "
          f"{EPISODE_LENGTH}-step budget, {r['recovered_in_episode']}/{rec_n} within the original episode; "
          f"unrecoverable {unrecoverable}/{n} (unstable {o['unstable']}, object out of reach {o['out_of_reach']}, "
          f"thrown out of reach {o['thrown']}, "
          f"arm in the table / finger off its range {o['impossible']}), already solved {o['solved']}/{n}; "
          f"failed seeds: {r['failed']}; from the impossible states anyway: {r['impossible_recovered']}/"
          f"{o['impossible']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=200, help="episodes per task and measurement")
    parser.add_argument("--seed0", type=int, default=0, help="first seed")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    parser.add_argument("--grasp-hysteresis", action="store_true", help="the expert option of the insertion preset")
    parser.add_argument("--break-friction", action="store_true", help="the expert option of the transfer-cube preset")
    args = parser.parse_args()
    seeds = range(args.seed0, args.seed0 + args.seeds)

    print(__doc__.split("Usage:")[0].strip())
    print()
    for task in args.tasks:
        env = make_env(task)
        expert = make_expert(task, grasp_hysteresis=args.grasp_hysteresis, break_friction=args.break_friction)
        perturber = make_expert(task)
        times: list[float] = []
        outside = 0
        reset_ok = []
        for s in tqdm(seeds, desc=f"{task}: from reset", leave=False):
            env.reset(seed=s)
            ok, out, _ = run_expert(env, expert, EPISODE_LENGTH, times)
            reset_ok.append(ok)
            outside += out
        results = {family: recovery(env, expert, perturber, seeds, family) for family in args.families}
        env.close()

        n = len(seeds)
        ms = 1000 * np.asarray(times)
        failed_reset = [s for s, ok in zip(seeds, reset_ok, strict=True) if not ok]
        print(f"== {task} ({n} seeds from {args.seed0}, grasp_hysteresis={args.grasp_hysteresis}, "
              f"break_friction={args.break_friction})")
        print(f"  success from reset: {sum(reset_ok)}/{n} = {100 * np.mean(reset_ok):.1f}%; failed seeds: "
              f"{failed_reset}")
        for family, r in results.items():
            report(family, r, n)
            outside += r["outside"]
        print(f"  label cost (act): p50 {np.percentile(ms, 50):.3f} ms, p95 {np.percentile(ms, 95):.3f} ms over "
              f"{len(ms)} calls")
        print(f"  actions outside action_space: {outside}")


if __name__ == "__main__":
    main()
