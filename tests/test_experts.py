"""Closed-loop scripted experts: Markov property, success, recovery, batching, seeded noise, bad input.

Real physics throughout; episodes stop at success, so the file runs in well under a minute on 2 cores.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from fixtures import insertion_expert

from lerobot_dagger.envs import EPISODE_LENGTH, TASKS, make_env, make_expert
from lerobot_dagger.envs.aloha.experts import ArmPhase, ExpertPhase, InsertionExpert, TransferCubeExpert
from lerobot_dagger.envs.aloha.robot import START_ARM_POSE
from lerobot_dagger.schema import GRIPPER_DIMS

TASK_NAMES = tuple(TASKS)
#: Index of each task's dropping arm's gripper in the 14-D action (right arm in both tasks).
RIGHT_GRIPPER = GRIPPER_DIMS[1]


@pytest.fixture(scope="module", params=TASK_NAMES)
def task(request):
    return request.param


@pytest.fixture(scope="module")
def env_expert(task):
    env = make_env(task)
    yield env, make_expert(task)
    env.close()


def _run(env, expert, state_fn=None, steps=EPISODE_LENGTH, start=0):
    """Step `env` with the expert until success; returns (success, steps taken, actions)."""
    u = env.unwrapped
    actions = []
    for t in range(start, steps):
        a = expert.act(u.get_state())
        if state_fn is not None:
            a = state_fn(t, a)
        actions.append(a)
        _, _, terminated, _, info = env.step(a)
        if info["is_success"]:
            return True, t + 1, np.array(actions)
    return False, steps, np.array(actions)


@pytest.mark.parametrize("seed", [0, 1])
def test_success_from_reset_and_actions_in_space(env_expert, seed):
    env, expert = env_expert
    env.reset(seed=seed)
    success, steps, actions = _run(env, expert)
    assert success, f"expert failed on seed {seed}"
    space = env.unwrapped.action_space
    assert actions.shape[1:] == (14,)
    assert all(space.contains(a.astype(np.float32)) for a in actions)


def test_same_state_through_two_histories_gets_same_label(task):
    env_a, env_b = make_env(task), make_env(task)
    expert = make_expert(task)
    ua, ub = env_a.unwrapped, env_b.unwrapped
    env_a.reset(seed=3)
    for _ in range(40):
        env_a.step(expert.act(ua.get_state()))
    state = ua.get_state()
    # Another history: other objects, other (random) arm motions, then the same snapshot restored.
    env_b.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(15):
        env_b.step(ua.action_space.sample() * 0 + rng.uniform(ua.action_space.low, ua.action_space.high) * 0.2)
    ub.set_state(state)
    same = ub.get_state()
    first = expert.act(state)
    # Label other states in between: no hidden memory may carry over.
    expert.label([ub.get_state() for _ in range(2)])
    env_b.step(first)
    expert.act(ub.get_state())
    np.testing.assert_array_equal(expert.act(same), first)
    np.testing.assert_array_equal(make_expert(task).act(same), first)
    assert expert.phase(state) == expert.phase(same)
    env_a.close(), env_b.close()


def test_batched_labels_match_single(env_expert):
    env, expert = env_expert
    u = env.unwrapped
    env.reset(seed=2)
    states = []
    for _ in range(30):
        states.append(u.get_state())
        env.step(expert.act(states[-1]))
    labels = expert.label(states)
    assert labels.shape == (30, 14) and labels.dtype == np.float64
    np.testing.assert_array_equal(labels, np.stack([expert.act(s) for s in states]))
    assert expert.label([]).shape == (0, 14)


def test_phase_is_readable(env_expert):
    env, expert = env_expert
    env.reset(seed=0)
    phase = expert.phase(env.unwrapped.get_state())
    assert isinstance(phase, ExpertPhase) and isinstance(phase.right, ArmPhase)
    assert phase.right is ArmPhase.REACH


def _hold_then_drop(task, seed, drop_steps=20):
    """Run the expert until the right arm carries its object in the air, then force its gripper open."""
    env = make_env(task)
    expert = make_expert(task)
    u = env.unwrapped
    env.reset(seed=seed)
    obj = 16  # first object's qpos: cube / peg position
    dropped_at = None
    t = 0
    while t < EPISODE_LENGTH:
        state = u.get_state()
        a = expert.act(state)
        if dropped_at is None and expert.phase(state).right is ArmPhase.CARRY and state.qpos[obj + 2] > 0.08:
            dropped_at = t
        if dropped_at is not None and t < dropped_at + drop_steps:
            a[RIGHT_GRIPPER] = 1.0  # operator error: let go
        _, _, _, _, info = env.step(a)
        t += 1
        if dropped_at is not None and t == dropped_at + drop_steps:
            break
    return env, expert, dropped_at, t


def test_recovers_from_dropped_object(task):
    env, expert, dropped_at, t = _hold_then_drop(task, seed=4)
    assert dropped_at is not None, "expert never carried the object"
    u = env.unwrapped
    # Let the object land: it must actually have been dropped.
    for _ in range(10):
        env.step(expert.act(u.get_state()))
    assert u.data.qpos[18] < 0.05, "object was not dropped"
    success, _, _ = _run(env, expert, steps=EPISODE_LENGTH + 200, start=t + 10)
    assert success, f"no recovery after a drop at step {dropped_at}"
    env.close()


def test_noise_is_seeded(task):
    env = make_env(task)
    u = env.unwrapped
    env.reset(seed=0)
    state = u.get_state()
    a1 = [make_expert(task, noise_std=0.05, seed=7) for _ in range(2)]
    seq = [[e.act(state) for _ in range(3)] for e in a1]
    np.testing.assert_array_equal(seq[0], seq[1])
    other = make_expert(task, noise_std=0.05, seed=8).act(state)
    assert not np.array_equal(other, seq[0][0])
    clean = make_expert(task).act(state)
    assert not np.array_equal(seq[0][0], clean)
    np.testing.assert_array_equal(a1[0].label([state])[0], clean)  # labels stay clean
    space = u.action_space
    assert all(space.contains(a.astype(np.float32)) for a in seq[0])
    env.close()


def test_reset_reseeds_noise_per_episode(task):
    env = make_env(task)
    u = env.unwrapped
    env.reset(seed=0)
    state = u.get_state()
    expert = make_expert(task, noise_std=0.05, delay_steps=1, seed=1)
    expert.act(state), expert.act(state)
    expert.reset(seed=5)  # buffer cleared, generator restarted
    first = [expert.act(state) for _ in range(3)]
    fresh = make_expert(task, noise_std=0.05, delay_steps=1, seed=5)
    np.testing.assert_array_equal(first, [fresh.act(state) for _ in range(3)])
    expert.reset(seed=5)
    np.testing.assert_array_equal(first, [expert.act(state) for _ in range(3)])
    assert expert.seed == 5
    expert.reset()  # no seed: the generator carries on, so the noise differs from the episode start
    assert not np.array_equal(expert.act(state), first[0])
    env.close()


def test_delay_and_skill(task):
    env = make_env(task)
    u = env.unwrapped
    env.reset(seed=0)
    delayed, clean = make_expert(task, delay_steps=2), make_expert(task)
    states, outs = [], []
    for _ in range(5):
        states.append(u.get_state())
        outs.append(delayed.act(states[-1]))
        env.step(clean.act(states[-1]))
    for i in range(5):
        np.testing.assert_array_equal(outs[i], clean.act(states[max(0, i - 2)]))
    delayed.reset()
    np.testing.assert_array_equal(delayed.act(states[4]), clean.act(states[4]))
    # A slower operator moves its tool targets less per step.
    slow = make_expert(task, skill=0.5, seed=0).label([states[0]])[0]
    fast = clean.act(states[0])
    q0 = states[0].qpos
    assert np.abs(slow[7:13] - q0[8:14]).sum() < np.abs(fast[7:13] - q0[8:14]).sum()
    env.close()


def test_bad_input_raises_clearly():
    cube, ins = make_env("transfer_cube"), make_env("insertion")
    cube.reset(seed=0), ins.reset(seed=0)
    expert = make_expert("transfer_cube")
    with pytest.raises(ValueError, match="insertion"):
        expert.act(ins.unwrapped.get_state())
    state = cube.unwrapped.get_state()
    with pytest.raises(ValueError, match="shape"):
        expert.act(dataclasses.replace(state, physics=state.physics[:-1]))
    with pytest.raises(ValueError, match="non-finite"):
        expert.act(dataclasses.replace(state, physics=np.full_like(state.physics, np.nan)))
    with pytest.raises(TypeError, match="SimState"):
        expert.act(state.qpos)
    with pytest.raises(TypeError, match="sequence"):
        expert.label(state)
    with pytest.raises(ValueError, match="Unknown task"):
        make_expert("transfer_cub")
    for bad in ({"noise_std": -1.0}, {"delay_steps": 1.5}, {"skill": 0.0}, {"skill": 1.5}):
        with pytest.raises(ValueError):
            make_expert("insertion", **bad)
    with pytest.raises(ValueError, match="InsertionExpert cannot label task 'transfer_cube'"):
        InsertionExpert(TASKS["transfer_cube"])
    assert isinstance(TransferCubeExpert(TASKS["transfer_cube"]), TASKS["transfer_cube"].expert)
    cube.close(), ins.close()


def test_stalled_ik_goes_home_and_recovers():
    """An arm whose wrist angle is pinned at the IK bound far from its target (a posture a bad policy left: the
    IK rolls the wrist instead of un-pitching it, creeping for hundreds of steps) goes HOME, then picks."""
    env = make_env("transfer_cube")
    expert = make_expert("transfer_cube")
    u = env.unwrapped
    env.reset(seed=0)
    # Right arm: waist, shoulder, elbow near the start pose, wrist angle at its IK bound (-1.8675 + 0.15).
    u.data.qpos[8:14] = [-0.02, -0.89, 1.27, 0.07, -1.70, -0.26]
    mujoco.mj_forward(u.model, u.data)
    state = u.get_state()
    assert expert.phase(state).right is ArmPhase.HOME
    success, steps, _ = _run(env, expert)
    assert success, "no recovery from a wrist pinned at its IK bound"
    env.close()


def test_a_far_raised_arm_goes_home_before_it_reaches():
    """An empty-handed arm left raised and far from its object (the right arm of benchmarks/expert_quality.py's
    noisy-expert seed 63, tool 0.74 m up) goes HOME first: the insertion is done in 155 steps; reaching straight
    from there with the IK's capped Cartesian steps (2-3 mm a step from this posture) takes 275."""
    env = make_env("insertion")
    u = env.unwrapped
    steps = {}
    for far_reach in (True, False):
        env.reset(seed=0)
        u.data.qpos[8:14] = [0.4, -1.22, 0.01, -0.01, 0.17, 0.22]
        mujoco.mj_forward(u.model, u.data)
        expert = insertion_expert(far_reach=far_reach, grasp_hysteresis=True)
        steps[far_reach] = (expert.phase(u.get_state()).right, _run(env, expert)[:2])
    env.close()
    (phase, (ok, used)), (straight_phase, (straight_ok, straight_used)) = steps[True], steps[False]
    assert phase is ArmPhase.HOME and straight_phase is ArmPhase.REACH
    assert ok and used < 200, f"solved={ok} in {used} steps"
    assert not straight_ok or straight_used > used + 80


def test_a_far_waist_turn_is_pushed_past_its_friction():
    """The left arm turned 1 rad away from its socket (reset seed 0): the IK's capped steps turn the waist 0.03-0.04
    rad a step, inside its 0.062 rad friction dead band, and it creeps; pushed one dead band further while it must
    still turn more than WAIST_TURN, the insertion is done 75 steps sooner (231 against 306)."""
    env = make_env("insertion")
    u = env.unwrapped
    used = {}
    for push in (True, False):
        env.reset(seed=0)
        u.data.qpos[0] = 1.0
        mujoco.mj_forward(u.model, u.data)
        expert = insertion_expert(waist_push=push, grasp_hysteresis=True)
        assert expert.phase(u.get_state()).left is ArmPhase.REACH
        used[push] = _run(env, expert)[:2]
    env.close()
    (ok, steps), (creep_ok, creep_steps) = used[True], used[False]
    assert ok and (not creep_ok or creep_steps > steps + 50), f"pushed: {ok} in {steps}, creeping: {creep_steps}"


def test_a_task_motion_pointing_home_is_not_sent_home():
    """Insertion seed 184 from reset: at step 93 the right arm approaches the socket with the peg while its joints
    happen to move towards the start pose at ~1 rad/s; HOME's momentum rule (meant for HOME's own 5-13 rad/s moves)
    once sent it HOME there and the peg fell. No arm goes HOME on this episode now, and the peg goes in."""
    env = make_env("insertion")
    expert = make_expert("insertion", grasp_hysteresis=True)
    u = env.unwrapped
    env.reset(seed=184)
    phases = []
    success, _, _ = _run(env, expert, state_fn=lambda t, a: phases.append(expert.phase(u.get_state())) or a)
    assert ArmPhase.HOME not in {p for both in phases for p in both}
    assert success, "insertion seed 184 not solved from reset"
    env.close()


def _random_joint_targets(env, seed, fraction=0.3, period=25):
    """A bad policy, exactly as benchmarks/expert_quality.py's odd seeds: 50-150 steps of smooth random joint
    waypoints near the start pose."""
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    steps = int(rng.integers(50, 151))
    low, high = u.action_space.low.astype(np.float64), u.action_space.high.astype(np.float64)
    center = np.concatenate([START_ARM_POSE[0:6], [0.1], START_ARM_POSE[8:14], [0.1]])
    half = fraction * (high - low) / 2
    previous = target = center
    for t in range(steps):
        if t % period == 0:
            previous, target = target, center + rng.uniform(-half, half)
            target[[6, 13]] = rng.uniform(0.0, 1.0, size=2)
        ramp = 0.5 - 0.5 * np.cos(np.pi * (t % period + 1) / period)
        env.step(np.clip(previous + ramp * (target - previous), low, high))


def test_insertion_recovers_after_random_joint_targets():
    """After the benchmark's seed-15 bad policy the peg is re-picked and swings in the fingertip grip; the damped
    alignment (ALIGN_GAIN) still inserts it (the undamped one chased the swing until the peg fell, 4 times)."""
    env = make_env("insertion")
    expert = make_expert("insertion")
    env.reset(seed=15)
    _random_joint_targets(env, seed=15)
    success, _, _ = _run(env, expert)
    assert success, "no insertion after the random-target perturbation"
    env.close()


def test_break_friction_pushes_resting_joints_a_dead_band():
    """At reset the arms rest and the first REACH step of shoulder / elbow lies inside the friction dead band: with
    `break_friction` those joints get a full dead band towards their target, nothing else changes, and the expert
    still solves the task."""
    env = make_env("transfer_cube")
    env.reset(seed=0)
    state = env.unwrapped.get_state()
    plain, pushing = make_expert("transfer_cube"), make_expert("transfer_cube", break_friction=True)
    delta = pushing.act(state) - plain.act(state)
    shoulder_elbow = np.array([0, 1, 2, 7, 8, 9])
    others = np.setdiff1d(np.arange(14), shoulder_elbow)
    np.testing.assert_array_equal(delta[others], 0.0)
    dead = np.concatenate([pushing._dead_band["left"][:3], pushing._dead_band["right"][:3]])
    changed = delta[shoulder_elbow] != 0
    assert changed.any()
    assert np.all(np.abs(delta[shoulder_elbow][changed]) < dead[changed])
    np.testing.assert_array_equal(pushing.act(state), pushing.act(state))  # still a function of the state
    ok, _, _ = _run(env, pushing)
    assert ok


def test_insertion_waist_bound_reaches_a_socket_in_the_front_corner():
    """A socket pushed into the left arm's front corner (x -0.24, y 0.32, turned 18°; where early noise left it on
    seed 179) needs the waist past -0.9 rad to grasp it square: the insertion expert's waist bound (1.3) lets the
    arm get there and lift it; the base bound (1.0) pins the IK at -0.9 and the arm hovers beside the socket."""

    class BaseWaist(InsertionExpert):
        HOME_WAIST = 1.0

    env = make_env("insertion")
    u = env.unwrapped
    lifted = {}
    for cls in (InsertionExpert, BaseWaist):
        env.reset(seed=179)
        u.data.qpos[23:30] = [-0.2407, 0.3229, 0.0228, 0.9878, 0.0217, 0.0037, 0.1543]  # socket free joint
        mujoco.mj_forward(u.model, u.data)
        expert = cls(TASKS["insertion"], grasp_hysteresis=True)
        waist = []
        for _ in range(350):
            waist.append(float(u.data.qpos[0]))
            env.step(expert.act(u.get_state()))
        lifted[cls] = (float(u.data.qpos[25]), min(waist))
    env.close()
    assert lifted[InsertionExpert][0] > 0.1 and lifted[InsertionExpert][1] < -0.95
    assert lifted[BaseWaist][0] < 0.03 and lifted[BaseWaist][1] > -0.91


def _gripper_reversals(task: str, seed: int, **options) -> tuple[bool, int]:
    """(success, how often a gripper label flips from closed back to open and closed again) of one expert episode."""
    env, expert = make_env(task), make_expert(task, **options)
    env.reset(seed=seed)
    labels, success = [], False
    for _ in range(EPISODE_LENGTH):
        action = expert.act(env.unwrapped.get_state())
        labels.append(action[list(GRIPPER_DIMS)] < 0.5)
        _, _, _, _, info = env.step(action)
        if info["is_success"]:
            success = True
            break
    env.close()
    closed = np.array(labels)
    flips = 0
    for arm in range(closed.shape[1]):
        c = closed[:, arm]
        first = np.flatnonzero(c)
        if first.size:  # open labels between the first close and the last close: re-opened and closed again
            window = c[first[0]:first[-1] + 1]
            flips += int(np.count_nonzero(window[1:] & ~window[:-1]))
    return success, flips


def test_grasp_hysteresis_keeps_success_and_steadies_the_gripper_labels():
    """With `grasp_hysteresis` the expert still solves insertion, and its gripper labels flip back less often."""
    plain = [_gripper_reversals("insertion", s) for s in range(3)]
    steady = [_gripper_reversals("insertion", s, grasp_hysteresis=True) for s in range(3)]
    assert all(ok for ok, _ in plain + steady)
    assert sum(f for _, f in steady) < sum(f for _, f in plain)
