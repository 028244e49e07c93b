"""Inference latency in SRILOffload (delayed chunks, sync vs async), checked against a step-by-step reference."""
from __future__ import annotations

import contextlib
import itertools
import json
import math
import warnings

import pytest
import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl.evaluation.metrics import loop_time
from sril_trl.evaluation.rollout import TimedPolicy
from sril_trl.transforms.latency import hold_uncovered, max_covering, measured_delay
from sril_trl.transforms.offload import SRILOffload, episode_totals
from test_offload import (
    ChunkPolicy,
    ToyEnv,
    executed_actions,
    random_chunks,
    regime_chunks,
    reference_episode,
    skip_flags,
)

TIME = ("timing", "policy_s")


# ---------------------------------------------------------------------------------------------- reference
def delayed_reference(fn, env_id, *, K, C, A=14, mode, execution, delays, m=0.05, cot=0.8, mced=2, mcod=3,
                      max_steps=20):
    """The timeline of sril_trl.transforms.latency, one control step at a time, with an explicit list of the
    chunks received so far. ``delays(call, t)``: the delay of the episode's call number ``call`` made on the
    observation of world step ``t``. The start command is ToyEnv's, zeros.

    Two clocks: the world's ``t`` and the plan's ``p``. A chunk predicts plan steps from the one of its call.
    In async the plan moves with the world (``p == t``); in sync it stops while the robot waits, so the
    held steps do not move it."""
    chunks = []  # (plan step of the call, first plan step it may drive, chunk), in arrival order
    t, p, call, last = 0, 0, 0, torch.zeros(A, dtype=torch.float64)
    out = {"actions": [], "skips": [], "outer": [], "held": [], "cors": [], "delays": [], "offloaded": []}

    def covering(u):
        return [c[u - s, :A] for s, first, c in chunks if first <= u < s + K]

    def command(u):  # None: nothing covers plan step u (hold)
        preds = covering(u)
        if not preds:
            return None
        w = torch.tensor([math.exp(-m * (len(preds) - 1 - i)) for i in range(len(preds))], dtype=torch.float64)
        return (torch.stack(preds) * w[:, None]).sum(0) / w.sum()

    def cor_and_count(u):
        preds = covering(u)
        if not preds:
            return 0.0, 0
        return math.exp(-float(torch.stack(preds).std(0, unbiased=False).mean())), len(preds)

    def join(chunk, first):
        nonlocal chunks
        entry = (p, first, chunk)
        chunks = [entry] if mode == "act_chunk" else chunks + [entry]

    while True:
        d = delays(call, t)
        call += 1
        chunk = fn(env_id, t, K, C).float().double()  # what the policy hands over (float32)
        if execution == "sync" or d == 0:
            plan = [None] * d  # the robot waits, and the plan with it
            join(chunk, p)  # the whole chunk: its first prediction is for the plan step the robot is at
            plan.append(command(p))
            cor, count = cor_and_count(p + 1)
            room, own, waits = K - 1, d + 1, d
        else:
            plan = [command(p + i) for i in range(d)]  # the chunks already received
            join(chunk, p + d)  # its predictions for the d steps run meanwhile are past
            cor, count = cor_and_count(p + d)
            room, own, waits = K - 2 * d, d, 0
        room = max(room, 0)
        extra = {"act_te": 0, "act_chunk": room,
                 "sril": min(mcod, room) if cor > cot and count >= mced else 0}[mode]
        plan += [command(p + len(plan) - waits + i) for i in range(extra)]
        steps = held = 0
        done = False
        for i, action in enumerate(plan):
            if action is None:
                action, held = last, held + 1
            out["actions"].append(action)
            out["skips"].append(i < len(plan) - 1)
            last = action
            t += 1
            steps += 1
            if t >= max_steps:
                done = True
                break
        p += max(0, steps - waits)
        for key, value in (("outer", steps), ("held", held), ("cors", cor), ("delays", d),
                           ("offloaded", max(0, steps - own))):
            out[key].append(value)
        if done:
            return out


def check_against(rollout, base, ref, episode=0):
    """The rollout of one env (time dim only) reproduces ``ref`` exactly (actions to float32 precision)."""
    torch.testing.assert_close(executed_actions(base, episode), torch.stack(ref["actions"]), rtol=0, atol=1e-5)
    assert skip_flags(base, episode) == ref["skips"]
    diag = rollout["next", "sril"]
    assert diag["steps"].squeeze(-1).tolist() == ref["outer"]
    if "delay" in diag.keys():
        assert diag["held"].squeeze(-1).tolist() == ref["held"]
        assert diag["delay"].squeeze(-1).tolist() == ref["delays"]
    else:  # delay=0: the undelayed loop writes no delay diagnostics
        assert set(ref["delays"]) == {0} and set(ref["held"]) == {0}
    assert diag["offloaded"].squeeze(-1).tolist() == ref["offloaded"]
    torch.testing.assert_close(diag["cor"].squeeze(-1).double(), torch.tensor(ref["cors"], dtype=torch.float64),
                               rtol=0, atol=1e-5)


def fixed(d):
    return lambda call, t: d


def rollout_of(transform, fn, K, max_steps, policy=None):
    base = ToyEnv(max_steps=max_steps)
    env = TransformedEnv(base, transform)
    policy = ChunkPolicy(fn, K, 14) if policy is None else policy
    return base, policy, env.rollout(1000, policy)


# ---------------------------------------------------------------------------------------------- timeline
CHUNKS = {"act_te": random_chunks(seed=11), "act_chunk": random_chunks(seed=12),
          "sril": regime_chunks(seed=13, noisy=0.5, period=4)}


def still_regime_chunks(seed=0, calm=0.01, noisy=0.5, period=4):
    """A fixed target + noise whose scale alternates every ``period`` world steps. regime_chunks' trajectory
    is indexed by the world step, which a sync plan does not follow (its clock stops while the robot waits),
    so there the older chunks would disagree by construction and sril would never offload."""

    def fn(env_id, s, K, C):
        g = torch.Generator().manual_seed(seed * 100_003 + env_id * 1009 + s)
        scale = calm if ((s // period) + env_id) % 2 == 0 else noisy
        return torch.sin(torch.arange(C, dtype=torch.float64)).expand(K, C) + scale * torch.randn(
            K, C, generator=g, dtype=torch.float64)

    return fn


SYNC_CHUNKS = {**CHUNKS, "sril": still_regime_chunks(seed=13)}


@pytest.mark.parametrize("mode, execution, d", list(itertools.product(
    ("act_te", "act_chunk", "sril"), ("sync", "async"), (0, 1, 3))))
def test_delayed_timeline_matches_the_step_by_step_reference(mode, execution, d):
    K, T = 8, 23
    fn = (SYNC_CHUNKS if execution == "sync" else CHUNKS)[mode]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # mced=2 can be met in every case (sync: 7 cover, async d=3: 2)
        transform = SRILOffload(K, mode=mode, m=0.05, cot=0.8, mced=2, mcod=3, delay=d, execution=execution)
    base, policy, rollout = rollout_of(transform, fn, K, T)
    ref = delayed_reference(fn, 0, K=K, C=14, mode=mode, execution=execution, delays=fixed(d), max_steps=T)
    check_against(rollout, base, ref)
    assert policy.calls == len(ref["outer"]) == rollout.shape[0]
    totals = {k: int(v) for k, v in episode_totals(rollout).items()}
    assert totals["control_steps"] == T and totals.get("held_steps", 0) == sum(ref["held"])
    assert totals.get("delay_steps", 0) == d * len(ref["outer"])
    if mode == "sril":  # the offloading decisions vary along the episode
        assert 0 < sum(ref["offloaded"]) and min(ref["offloaded"]) == 0


@pytest.mark.parametrize("mode", ["act_te", "act_chunk", "sril"])
@pytest.mark.parametrize("d", [1, 3])
def test_sync_executes_the_undelayed_plan_after_each_wait(mode, d):
    # a blocking call costs d held steps and nothing else: the commands executed between the waits are the
    # undelayed loop's, given the same observations (the toy policy's chunks depend on the world step, so
    # feed the undelayed run the world steps the delayed run observed)
    K, T = 8, 40
    fn = SYNC_CHUNKS[mode]
    kwargs = dict(mode=mode, m=0.05, cot=0.8, mced=2, mcod=3)
    base, _, rollout = rollout_of(SRILOffload(K, **kwargs, delay=d, execution="sync"), fn, K, T)
    steps = rollout["next", "sril", "steps"].squeeze(-1).tolist()
    held = rollout["next", "sril", "held"].squeeze(-1).tolist()
    assert held[:-1] == [d] * (len(held) - 1)  # every call waits d steps (the last may be cut by the limit)
    calls = [sum(steps[:i]) for i in range(len(steps))]  # the world step of each call's observation
    moved = [s - h for s, h in zip(steps, held)]
    plan_steps = [sum(moved[:i]) for i in range(len(moved))]
    observed = dict(zip(plan_steps, calls))  # undelayed call at plan step -> the world step it should see
    undelayed_fn = lambda env_id, t, K, C: fn(env_id, observed[t], K, C)
    ubase, _, urollout = rollout_of(SRILOffload(K, **kwargs), undelayed_fn, K, sum(moved))
    # the same outer steps (a call whose wait the episode limit cut moved the plan by none)
    assert urollout["next", "sril", "steps"].squeeze(-1).tolist() == [m for m in moved if m]
    executed, undelayed = executed_actions(base), executed_actions(ubase)
    keep = torch.tensor([i - c >= d for c, n in zip(calls, steps) for i in range(c, c + n)])
    torch.testing.assert_close(executed[keep], undelayed[: int(keep.sum())], rtol=0, atol=1e-6)
    first = [c + d for c in calls if c + d < T]  # after each wait: the new chunk's first prediction ...
    if mode == "act_chunk":  # ... alone (open loop) ...
        for c in calls[: len(first)]:
            torch.testing.assert_close(executed[c + d], fn(0, c, K, 14)[0].double(), rtol=0, atol=1e-6)
    else:  # ... or ensembled with the older predictions for the same plan step
        ref = delayed_reference(fn, 0, K=K, C=14, mode=mode, execution="sync", delays=fixed(d), max_steps=T)
        torch.testing.assert_close(executed[first], torch.stack(ref["actions"])[first], rtol=0, atol=1e-5)


def test_hand_derived_schedules():
    # act_te, K=4, d=2 (the module docstring's worked example): sync waits 2 of every 3 steps, async holds
    # only while its first chunk is in flight, then executes 2 buffered steps per call
    fn = random_chunks(seed=14)
    for execution, steps, held in (("sync", [3, 3, 3], [2, 2, 2]), ("async", [2, 2, 2, 2, 1], [2, 0, 0, 0, 0])):
        base, _, rollout = rollout_of(SRILOffload(4, mode="act_te", delay=2, execution=execution), fn, 4, 9)
        assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == steps
        assert rollout["next", "sril", "held"].squeeze(-1).tolist() == held
        c = {s: fn(0, s, 4, 14).float().double() for s in range(0, 9)}
        w = [math.exp(0.01 * k) for k in range(3)]  # act_te's m = -0.01: w_k = exp(0.01 k), k = 0 the newest
        plan1 = (w[1] * c[0][1] + w[0] * c[3][0]) / (w[1] + w[0])  # sync: both waited for plan step 1
        plan2 = (w[2] * c[0][2] + w[1] * c[3][1] + w[0] * c[6][0]) / sum(w)
        expected = {"sync": [0, 0, c[0][0], c[0][0], c[0][0], plan1, plan1, plan1, plan2],
                    "async": [0, 0, c[0][2], c[0][3], c[2][2], c[2][3], c[4][2], c[4][3], c[6][2]]}[execution]
        expected = torch.stack([torch.zeros(14, dtype=torch.float64) if isinstance(e, int) else e for e in expected])
        torch.testing.assert_close(executed_actions(base), expected, rtol=0, atol=1e-6)
    # act_chunk, K=5, d=1, async: the chunk runs open loop K-2d = 3 steps after it arrives, its last step
    # is executed while the next call is in flight (no hold after the first call)
    _, _, rollout = rollout_of(SRILOffload(5, mode="act_chunk", delay=1, execution="async"), fn, 5, 12)
    assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [4, 4, 4]
    assert rollout["next", "sril", "held"].squeeze(-1).tolist() == [1, 0, 0]


@pytest.mark.parametrize("K, d, execution, most", [
    (10, 2, "sync", 9), (10, 2, "async", 4), (8, 3, "sync", 7), (12, 1, "async", 11), (9, 0, "sync", 8)])
def test_max_covering_is_the_most_predictions_an_offloading_decision_sees(K, d, execution, most):
    # hand count, K=10, d=2, async: calls at T, T-2, T-4, T-6 cover T+2 (T-8's ends at T+1); sync: on the plan's
    # clock the calls are one step apart, as without a delay: calls at plan steps P, P-1, .., P-8 cover P+1
    assert max_covering(K, d, execution) == most
    agree = lambda env_id, s, K, C: torch.zeros(K, C, dtype=torch.float64)  # COR = 1: only mced decides
    for mced, offloads in ((most, True), (most + 1, False)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            transform = SRILOffload(K, mode="sril", cot=0.8, mced=mced, mcod=3, delay=d, execution=execution)
        base, _, rollout = rollout_of(transform, agree, K, 40)
        ref = delayed_reference(agree, 0, K=K, C=14, mode="sril", execution=execution, delays=fixed(d), mced=mced,
                                mcod=3, max_steps=40)
        check_against(rollout, base, ref)
        assert (sum(ref["offloaded"]) > 0) is offloads, mced


def test_the_default_mced_is_capped_by_the_delay_and_a_larger_one_warns():
    assert [SRILOffload(50, mode="sril", delay=d, execution=e).mced for d, e in (
        (0, "sync"), (8, "sync"), (12, "sync"), (8, "async"), (12, "async"), ("measured", "async"))] == [5, 5, 5, 5, 4, 5]
    assert SRILOffload(4, mode="sril").mced == 3  # min(5, K-1), as before
    with pytest.warns(UserWarning, match=r"^SRILOffload: mced=5 never offloads with delay=12 \(async\): at most 4 "
                                         r"predictions cover the step it decides for$"):
        SRILOffload(50, mode="sril", mced=5, delay=12, execution="async")
    with pytest.warns(UserWarning, match=r"^SRILOffload: mced=8 never offloads: at most 7 predictions cover"):
        SRILOffload(8, mode="sril", mced=8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SRILOffload(50, mode="act_te", mced=5, delay=12, execution="async")  # only sril offloads
        SRILOffload(50, mode="sril", mced=5, delay=12)  # sync: the delay does not thin the ensemble


def test_a_chunk_later_than_its_horizon_is_dropped_in_async_and_waited_for_in_sync():
    K, d, T = 3, 4, 14
    fn = random_chunks(seed=15)
    for execution in ("sync", "async"):
        base, _, rollout = rollout_of(SRILOffload(K, mode="act_te", m=0.05, delay=d, execution=execution), fn, K, T)
        ref = delayed_reference(fn, 0, K=K, C=14, mode="act_te", execution=execution, delays=fixed(d), max_steps=T)
        check_against(rollout, base, ref)
        if execution == "async":  # the world moved past the whole chunk: ToyEnv's start command, held throughout
            assert executed_actions(base).eq(0).all()
            assert int(episode_totals(rollout)["held_steps"]) == T
        else:  # the robot waited 4 steps, then starts the chunk from its first prediction
            assert rollout["next", "sril", "held"].squeeze(-1).tolist() == [4, 4, 4]
            torch.testing.assert_close(executed_actions(base)[4], fn(0, 0, K, 14)[0].double(), rtol=0, atol=1e-6)


def test_hold_repeats_positions_without_velocity_feedforward():
    actions = torch.arange(12, dtype=torch.float64).reshape(1, 3, 4)
    covered = torch.tensor([[True, False, True]])
    held = hold_uncovered(actions, covered, torch.tensor([[-1.0, -2.0]]))
    assert held[0].tolist() == [[0, 1, 2, 3], [0, 1, 0, 0], [8, 9, 10, 11]]
    none = hold_uncovered(actions, torch.zeros(1, 3, dtype=torch.bool), torch.tensor([[-1.0, -2.0]]))
    assert none[0].tolist() == [[-1, -2, 0, 0]] * 3


# ---------------------------------------------------------------------------------------------- delay 0
@pytest.mark.parametrize("mode", ["act_te", "act_chunk", "sril"])
def test_delay_zero_is_todays_loop(mode):
    K, T = 6, 23
    fn = CHUNKS[mode]
    kwargs = dict(mode=mode, m=0.05, cot=0.8, mced=2, mcod=3)
    runs = {}
    for name, extra in (("default", {}), ("sync", {"delay": 0}), ("async", {"delay": 0, "execution": "async"})):
        runs[name] = rollout_of(SRILOffload(K, **kwargs, **extra), fn, K, T)
    base, policy, rollout = runs["default"]
    for name in ("sync", "async"):
        other_base, other_policy, other = runs[name]
        assert torch.equal(executed_actions(other_base), executed_actions(base))
        assert skip_flags(other_base) == skip_flags(base) and other_policy.calls == policy.calls
        assert set(other["next", "sril"].keys()) == {"cor", "steps", "offloaded", "rendered"}
        assert (other["next", "sril"] == rollout["next", "sril"]).all()
    # the undelayed path is the paper's loop (test_offload's reference)
    ref = reference_episode(fn, 0, K=K, C=14, A=14, mode=mode, m=0.05, cot=0.8, mced=2, mcod=3, max_steps=T)
    torch.testing.assert_close(executed_actions(base), torch.stack(ref["actions"]), rtol=0, atol=1e-5)
    # a measured delay whose calls all fit in one period goes through the delayed planner: same loop, bit for bit
    fast = TimedPolicy(ChunkPolicy(fn, K, 14), clock=fake_clock([0.019]))
    measured_base, measured_policy, measured = rollout_of(SRILOffload(K, **kwargs, delay="measured"), fn, K, T,
                                                          policy=fast)
    assert torch.equal(executed_actions(measured_base), executed_actions(base))
    assert skip_flags(measured_base) == skip_flags(base)
    for key in ("cor", "steps", "offloaded", "rendered"):
        assert torch.equal(measured["next", "sril", key], rollout["next", "sril", key]), key
    assert measured["next", "sril", "delay"].eq(0).all() and measured["next", "sril", "held"].eq(0).all()


# ---------------------------------------------------------------------------------------------- measured
def fake_clock(durations):
    """A clock for TimedPolicy (called at the start and end of each call): call i lasts durations[i % n]."""
    state = {"now": 0.0, "calls": 0}

    def clock():
        if state["calls"] % 2:  # an end: advance by this call's duration
            state["now"] += durations[(state["calls"] // 2) % len(durations)]
        state["calls"] += 1
        return state["now"]

    return clock


def test_measured_delay_boundaries():
    compute = torch.tensor([0.0, 0.005, 0.02, 0.0200001, 0.04, 0.06, 0.243])
    assert measured_delay(compute, 0.02).tolist() == [0, 0, 0, 1, 1, 2, 12]
    for bad in (-0.001, float("nan")):
        with pytest.raises(ValueError, match="measured compute times must be finite and >= 0 s"):
            measured_delay(torch.tensor([bad]), 0.02)


@pytest.mark.parametrize("execution", ["sync", "async"])
def test_measured_delay_from_a_fake_clock(execution):
    K, T = 6, 25
    durations = [0.005, 0.03, 0.07, 0.02, 0.041]  # d = 0, 1, 3, 0, 2, then again
    expected = [0, 1, 3, 0, 2]
    fn = CHUNKS["sril"]
    policy = TimedPolicy(ChunkPolicy(fn, K, 14), clock=fake_clock(durations))
    transform = SRILOffload(K, mode="sril", m=0.05, cot=0.8, mced=2, mcod=3, delay="measured", execution=execution)
    base, _, rollout = rollout_of(transform, fn, K, T, policy=policy)
    ref = delayed_reference(fn, 0, K=K, C=14, mode="sril", execution=execution,
                            delays=lambda call, t: expected[call % 5], max_steps=T)
    check_against(rollout, base, ref)
    compute = rollout.get(TIME).reshape(-1).tolist()
    assert compute == pytest.approx([durations[i % 5] for i in range(len(compute))])
    # the waiting is inside the steps: loop time is robot time (every call fits its d + 1 periods)
    steps = rollout["next", "sril", "steps"].reshape(-1).tolist()
    delays = rollout["next", "sril", "delay"].reshape(-1).tolist()
    assert loop_time(compute, steps, delays=delays) == pytest.approx(T * 0.02)


def test_measured_delay_needs_the_timing_key():
    env = TransformedEnv(ToyEnv(), SRILOffload(4, delay="measured"))
    td = env.reset().set(("vla_action", "chunk"), torch.zeros(4, 14))
    with pytest.raises(KeyError, match=r"delay='measured' reads the policy call's wall time \(s\) from "
                                       r"\('timing', 'policy_s'\), which the tensordict lacks"):
        env.step(td)
    held = TransformedEnv(ToyEnv(), SRILOffload(4, delay=1, hold_key=("observation", "nothing")))
    with pytest.raises(KeyError, match=r"delay=1 holds the last command, read from \('observation', 'nothing'\)"):
        held.step(held.reset().set(("vla_action", "chunk"), torch.zeros(4, 14)))


# ---------------------------------------------------------------------------------------------- batches
class TimedChunkPolicy(ChunkPolicy):
    """ChunkPolicy that also reports a per-env compute time, ``seconds(env_id, step)``."""

    def __init__(self, fn, K, C, seconds):
        super().__init__(fn, K, C)
        self.seconds = seconds
        self.out_keys = self.out_keys + [TIME]

    def forward(self, td):
        td = super().forward(td)
        steps = td["observation", "step"].reshape(-1).tolist()
        ids = td["observation", "env_id"].reshape(-1).tolist()
        td.set(TIME, torch.tensor([[self.seconds(e, s)] for e, s in zip(ids, steps)]).reshape(*td.batch_size, 1))
        return td


@pytest.mark.parametrize("execution", ["sync", "async"])
def test_per_env_delays_in_a_batched_env(execution):
    K, max_steps, n_outer = 6, (9, 100), 14
    fn = CHUNKS["sril"]

    def delay_of(env_id, t):  # env 0 alternates 0 / 2, env 1 cycles 1, 3, 0 with its step
        return (0, 2)[t % 2] if env_id == 0 else (1, 3, 0)[t % 3]

    policy = TimedChunkPolicy(fn, K, 14, lambda e, t: 0.02 * delay_of(e, t) + 0.01)
    envs = [ToyEnv(max_steps=max_steps[i], env_id=i) for i in range(2)]
    env = TransformedEnv(SerialEnv(2, [lambda e=e: e for e in envs]),
                         SRILOffload(K, mode="sril", m=0.05, cot=0.8, mced=2, mcod=3, delay="measured",
                                     execution=execution))
    rollout = env.rollout(n_outer, policy, break_when_any_done=False)  # env 0 finishes and restarts
    refs = [delayed_reference(fn, i, K=K, C=14, mode="sril", execution=execution,
                              delays=lambda call, t, i=i: delay_of(i, t), max_steps=max_steps[i]) for i in range(2)]
    assert refs[0]["outer"] != refs[1]["outer"][: len(refs[0]["outer"])]  # the schedules differ
    steps = rollout["next", "sril", "steps"].squeeze(-1)
    delays = rollout["next", "sril", "delay"].squeeze(-1)
    n0 = len(refs[0]["outer"])
    assert len(envs[0].episodes) >= 2
    for episode in range(len(envs[0].episodes) - 1):  # each complete episode of env 0, from an empty buffer
        torch.testing.assert_close(executed_actions(envs[0], episode), torch.stack(refs[0]["actions"]),
                                   rtol=0, atol=1e-5)
        assert skip_flags(envs[0], episode) == refs[0]["skips"]
        assert steps[0, episode * n0:(episode + 1) * n0].tolist() == refs[0]["outer"]
        assert delays[0, episode * n0:(episode + 1) * n0].tolist() == refs[0]["delays"]
    n_exec = int(steps[1].sum())
    torch.testing.assert_close(executed_actions(envs[1]), torch.stack(refs[1]["actions"][:n_exec]), rtol=0, atol=1e-5)
    assert steps[1].tolist() == refs[1]["outer"][:n_outer]
    assert delays[1].tolist() == refs[1]["delays"][:n_outer]
    assert rollout["next", "sril", "held"][1].squeeze(-1).tolist() == refs[1]["held"][:n_outer]


def test_batched_env_with_a_masked_env_keeps_its_buffer():
    # break_when_all_done steps only the unfinished env ("_step" mask): the finished one stays untouched
    K = 4
    envs = [ToyEnv(max_steps=s, env_id=i) for i, s in enumerate((3, 10))]
    env = TransformedEnv(SerialEnv(2, [lambda e=e: e for e in envs]), SRILOffload(K, mode="act_te", delay=1,
                                                                                 execution="async"))
    rollout = env.rollout(12, ChunkPolicy(random_chunks(seed=16), K, 14), break_when_any_done=False,
                          break_when_all_done=True)
    totals = episode_totals(rollout)
    assert totals["control_steps"].tolist() == [3, 10] and totals["policy_calls"].tolist() == [3, 10]
    assert len(envs[0].episodes[0]) == 3 and totals["held_steps"].tolist() == [1, 1]


# ---------------------------------------------------------------------------------------------- specs
@pytest.mark.parametrize("mode, execution", list(itertools.product(("sril", "act_te", "act_chunk"),
                                                                    ("sync", "async"))))
def test_check_env_specs_with_a_delay(mode, execution):
    kwargs = dict(mode=mode, cot=0.01, mced=1, delay=2, execution=execution)
    env = TransformedEnv(ToyEnv(max_steps=9), SRILOffload(4, **kwargs))
    check_env_specs(env)
    assert env.full_observation_spec["sril", "held"].dtype == torch.int64
    serial = SerialEnv(2, [lambda: ToyEnv(max_steps=7), lambda: ToyEnv(max_steps=9, env_id=1)])
    check_env_specs(TransformedEnv(serial, SRILOffload(4, **kwargs)))


def test_real_env_specs_with_a_delay():
    from sril_trl.envs import make_env

    for execution in ("sync", "async"):
        check_env_specs(TransformedEnv(make_env("transfer_cube", obs="state", seed=0, max_steps=8),
                                       SRILOffload(4, mode="sril", cot=0.01, mced=1, delay=2, execution=execution)))


@pytest.mark.parametrize("kwargs, match", [
    (dict(delay=-1), r"delay must be an int >= 0 or 'measured', got -1"),
    (dict(delay="abc"), r"delay must be an int >= 0 or 'measured', got 'abc'"),
    (dict(delay=1.5), r"delay must be an int >= 0 or 'measured', got 1.5"),
    (dict(delay=True), r"delay must be an int >= 0 or 'measured', got True"),
    (dict(execution="later"), r"execution must be one of \['sync', 'async'\], got 'later'"),
    (dict(delay="measured", dt=0.0), r"dt must be > 0, got 0.0"),
])
def test_bad_latency_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SRILOffload(4, **kwargs)


def test_loop_time_with_delays():
    # sync d=2 with a 50 ms call (fits 3 periods): 3 steps = 60 ms; a fixed d=0 for a 50 ms call: 50 ms
    assert loop_time([0.05], [3], delays=[2]) == pytest.approx(0.06)
    assert loop_time([0.05], [1], delays=[0]) == loop_time([0.05], [1]) == pytest.approx(0.05)
    # d=1 is too short for a 70 ms call (40 ms allowed): the loop stalls 30 ms
    assert loop_time([0.07, 0.001], [2, 2], delays=[1, 1]) == pytest.approx(0.04 + 0.03 + 0.04)
    with pytest.raises(ValueError, match="delays and steps must have the same length"):
        loop_time([0.1], [1], delays=[1, 2])


# ---------------------------------------------------------------------------------------------- eval, sweep, CLI
def tiny_checkpoint(tmp_path, preset, name, seed):
    from sril_trl.modules import make_policy, policy_checkpoint, save_checkpoint

    torch.manual_seed(seed)
    policy = make_policy(preset, chunk_size=5, d_model=16, nheads=2, enc_layers=1, task="transfer_cube")
    save_checkpoint(policy_checkpoint(policy, train_config={"seed": seed}), tmp_path / name / "checkpoint.pt")
    return str(tmp_path / name)


def test_evaluate_with_a_delay_counts_the_waiting_once(monkeypatch):
    from sril_trl.evaluation import evaluate, rollout
    from sril_trl.modules import make_policy

    ticks = iter(range(10**6))  # every policy call takes 0.5 ms: the accounting, not this machine's load, is tested
    timed = rollout.TimedPolicy
    monkeypatch.setattr(rollout, "TimedPolicy", lambda policy: timed(policy, clock=lambda: next(ticks) * 5e-4))
    torch.manual_seed(0)
    policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1, task="transfer_cube").eval()
    report = evaluate(policy, "transfer_cube", "act_te", episodes=1, max_steps=12, progress=False, delay=2)
    ep = report["episodes"][0]
    assert (ep["control_steps"], ep["policy_calls"]) == (12, 4)  # 3 steps per call, 2 of them held
    assert ep["extra"] == {"held_steps": 8, "delay_steps": 8}
    assert report["offload"]["delay"] == 2 and report["offload"]["execution"] == "sync"
    # a tiny policy's call is far below (d+1) DT: the loop never waits beyond the held steps
    assert ep["loop_time_s"] == pytest.approx(ep["robot_time_s"])
    assert report["summary"]["delay_mean"] == 2.0
    measured = evaluate(policy, "transfer_cube", "act_te", episodes=1, max_steps=12, progress=False,
                        delay="measured", execution="async")
    assert measured["episodes"][0]["control_steps"] == 12 and measured["summary"]["delay_mean"] >= 0


def test_tiny_latency_sweep_writes_rows_and_reuses_its_cache(tmp_path, monkeypatch):
    from sril_trl.evaluation import latency as sweep
    from sril_trl.evaluation import rollout

    act = [tiny_checkpoint(tmp_path, "act", f"act_s{s}", s) for s in (3, 4)]
    sril = [tiny_checkpoint(tmp_path, "sril", "sril_s5", 5)]
    cfg = sweep.LatencySweepConfig(task="transfer_cube", runs={"act": act, "sril": sril}, name="tiny", delays=[0, 2],
                                   episodes=1, max_steps=8, root=str(tmp_path / "results"))
    summary = sweep.run_latency_sweep(cfg, command="sril latency-sweep --name tiny")
    out = tmp_path / "results" / "tiny"
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["rows"] == json.loads(json.dumps(summary["rows"]))
    keys = [(r["variant"], r["execution"], r["delay"], r["train_seed"]) for r in on_disk["rows"]]
    assert keys == ([(v, e, d, s) for s in (3, 4) for v in ("act_chunk", "act_te") for e in ("sync", "async")
                     for d in (0, 2)] + [("sril", e, d, 5) for e in ("sync", "async") for d in (0, 2)])
    for row in on_disk["rows"]:
        for key in ("task", "variant", "execution", "delay", "train_seed", "episodes", "success_rate", "robot_time_s",
                    "loop_time_s", "policy_calls_mean", "stage_rates", "held_steps_mean", "delay_mean"):
            assert key in row, key
        assert row["episodes"] == 1 and set(row["stage_rates"]) == {"Lift", "Transfer"}
        assert row["offload"]["delay"] == row["delay"]
    # d = 0 is evaluated once per checkpoint and variant, reported under both executions
    evals = sorted(p.name for p in (out / "evals" / "transfer_cube").iterdir())
    assert len(evals) == 5 * 3 and "act_te_d0_act_s3.json" in evals and "sril_async_d2_sril_s5.json" in evals
    zero = [r for r in on_disk["rows"] if r["delay"] == 0 and r["variant"] == "act_te" and r["train_seed"] == 3]
    assert len(zero) == 2 and zero[0]["policy_calls_mean"] == zero[1]["policy_calls_mean"]
    table = (out / "table.md").read_text()
    assert "| ACT (No Integration) | async | 2 |" in table and (out / "success_vs_delay.png").exists()
    assert "over 2 training seed(s)" in table
    # resumable: a rerun evaluates nothing
    monkeypatch.setattr(rollout, "evaluate", lambda *a, **k: pytest.fail("a cached evaluation was redone"))
    again = sweep.run_latency_sweep(cfg, command="sril latency-sweep --name tiny")
    assert json.loads(json.dumps(again["rows"])) == on_disk["rows"]
    # a cached result of other settings is refused, not reused
    with pytest.raises(sweep.StaleResultError, match=r"act_chunk_d0_act_s3.json was made with other settings"):
        sweep.run_latency_sweep(sweep.LatencySweepConfig(**{**cfg.__dict__, "episodes": 2}))
    # so is a delayed sync result of the earlier timeline (it skipped the waited predictions): its settings lack
    # the sync timeline's name; async results and d = 0 were not affected and carry none
    old_sync = out / "evals" / "transfer_cube" / "act_te_sync_d2_act_s3.json"
    report = json.loads(old_sync.read_text())
    assert report["sweep_settings"].pop("sync") == "plan waits"
    assert "sync" not in json.loads((out / "evals" / "transfer_cube" / "act_te_async_d2_act_s3.json").read_text())[
        "sweep_settings"]
    old_sync.write_text(json.dumps(report))
    with pytest.raises(sweep.StaleResultError, match=r"act_te_sync_d2_act_s3.json was made with other settings"):
        sweep.run_latency_sweep(cfg)


def test_latency_sweep_cli(tmp_path, capsys):
    from sril_trl.cli import main

    act = tiny_checkpoint(tmp_path, "act", "act_s0", 0)
    code = main(["latency-sweep", "--task", "transfer_cube", "--act-run", act, "--variants", "act_te",
                 "--executions", "async", "--delays", "0,1", "--episodes", "1", "--max-steps", "6",
                 "--name", "cli", "--root", str(tmp_path / "results")])
    out = capsys.readouterr().out
    assert code == 0 and "| ACT | async | 1 |" in out and "| ACT | async | 0 |" in out
    rows = json.loads((tmp_path / "results" / "cli" / "summary.json").read_text())["rows"]
    assert [(r["variant"], r["execution"], r["delay"]) for r in rows] == [("act_te", "async", 0), ("act_te", "async", 1)]
    # --workers shares each evaluation's episodes between processes: the same episodes as the serial run
    assert main(["latency-sweep", "--task", "transfer_cube", "--act-run", act, "--variants", "act_te",
                 "--executions", "async", "--delays", "0,1", "--episodes", "3", "--max-steps", "6",
                 "--name", "serial", "--root", str(tmp_path / "results")]) == 0
    assert main(["latency-sweep", "--task", "transfer_cube", "--act-run", act, "--variants", "act_te",
                 "--executions", "async", "--delays", "0,1", "--episodes", "3", "--max-steps", "6", "--workers", "2",
                 "--name", "sharded", "--root", str(tmp_path / "results")]) == 0

    def episodes(name):
        evals = tmp_path / "results" / name / "evals" / "transfer_cube"
        return [[{k: e[k] for k in ("seed", "control_steps", "policy_calls", "max_stage", "extra")}
                 for e in json.loads(f.read_text())["episodes"]] for f in sorted(evals.iterdir())]

    assert episodes("sharded") == episodes("serial") and len(episodes("serial")[1]) == 3


@pytest.mark.parametrize("argv, message", [
    (["eval", "--run", "r", "--task", "transfer_cube", "--delay", "-1"],
     "sril eval: argument --delay: must be an int >= 0 or 'measured', got '-1'"),
    (["eval", "--run", "r", "--task", "transfer_cube", "--delay", "abc"],
     "sril eval: argument --delay: must be an int >= 0 or 'measured', got 'abc'"),
    (["eval", "--run", "r", "--task", "transfer_cube", "--execution", "later"],
     "sril eval: argument --execution: invalid choice: 'later' (choose from 'sync', 'async')"),
    (["latency-sweep", "--task", "transfer_cube", "--delays", "0,x"],
     "sril latency-sweep: argument --delays: --delays must be comma-separated ints >= 0 or 'measured', got '0,x'"),
    (["latency-sweep", "--task", "transfer_cube"],
     "sril latency-sweep: no checkpoint for the variants ['act_chunk', 'act_te', 'sril']: give --act-run and/or "
     "--sril-run (the presets they need: act, sril)"),
    (["latency-sweep", "--task", "transfer_cube", "--act-run", "nowhere"],
     "sril latency-sweep: no policy checkpoint at 'nowhere'"),
    (["latency-sweep", "--task", "transfer_cube", "--act-run", "x", "--delays", "1,1"],
     "sril latency-sweep: delays must be distinct, got [1, 1]"),
    (["latency-sweep", "--task", "transfer_cube", "--act-run", "x", "--executions", "later"],
     "sril latency-sweep: executions must be some of ['sync', 'async'], got ['later']"),
])
def test_cli_latency_errors(capsys, tmp_path, monkeypatch, argv, message):
    from sril_trl.cli import main

    monkeypatch.chdir(tmp_path)
    code = main(argv)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("sril")]
    assert code == 2 and lines == [message] if not message.endswith("'nowhere'") else lines[0].startswith(message)
