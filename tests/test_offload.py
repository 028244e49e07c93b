"""SRILOffload: temporal ensembling + cognitive offloading, checked against loop references of the formulas."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl.transforms.offload import SRILOffload, episode_totals

CHUNK = ("vla_action", "chunk")


# ---------------------------------------------------------------------------------------------- toy env
class ToyEnv(EnvBase):
    """Records every executed action and skip_render flag; stage = step % 3, reward = stage.

    Observation: ("observation", "last_action") = last executed action, ("observation", "step") = steps
    executed this episode, ("observation", "env_id"). Done at max_steps (truncated) or, if
    ``terminate_on_success``, at ``success_at`` (terminated). success is True only at step ``success_at``.
    """

    def __init__(self, action_dim=14, max_steps=20, success_at=None, terminate_on_success=True, env_id=0):
        super().__init__(batch_size=torch.Size([]))
        self.action_dim, self.max_steps, self.env_id = action_dim, max_steps, env_id
        self.success_at, self.terminate_on_success = success_at, terminate_on_success
        self.episodes: list[list[tuple[torch.Tensor, bool]]] = []
        self.observation_spec = Composite(
            observation=Composite(
                last_action=Unbounded((action_dim,)),
                step=Unbounded((1,), dtype=torch.int64),
                env_id=Unbounded((1,), dtype=torch.int64),
            ),
            rendered=Binary(n=1, dtype=torch.bool),
            stage=Unbounded((1,), dtype=torch.int64),
            success=Binary(n=1, dtype=torch.bool),
        )
        self.state_spec = Composite(skip_render=Binary(n=1, dtype=torch.bool))
        self.action_spec = Bounded(-5.0, 5.0, (action_dim,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool),
            terminated=Categorical(2, (1,), dtype=torch.bool),
            truncated=Categorical(2, (1,), dtype=torch.bool),
        )
        self.t = 0

    def _out(self, action, rendered, success=False, terminated=False, truncated=False):
        return TensorDict(
            {
                "observation": {
                    "last_action": action,
                    "step": torch.tensor([self.t]),
                    "env_id": torch.tensor([self.env_id]),
                },
                "rendered": torch.tensor([rendered]),
                "stage": torch.tensor([self.t % 3]),
                "success": torch.tensor([success]),
                "reward": torch.tensor([float(self.t % 3)]),
                "done": torch.tensor([terminated or truncated]),
                "terminated": torch.tensor([terminated]),
                "truncated": torch.tensor([truncated]),
            },
            [],
        )

    def _reset(self, tensordict=None, **kwargs):
        self.t = 0
        self.episodes.append([])
        out = self._out(torch.zeros(self.action_dim), True)
        out.set("skip_render", torch.zeros(1, dtype=torch.bool))
        return out.exclude("reward")

    def _step(self, tensordict):
        action = tensordict["action"].clone()
        skip = tensordict.get("skip_render", None)
        skip = bool(skip) if skip is not None else False
        self.t += 1
        self.episodes[-1].append((action, skip))
        success = self.success_at is not None and self.t == self.success_at
        terminated = success and self.terminate_on_success
        return self._out(action, not skip, success, terminated, self.t >= self.max_steps)

    def _set_seed(self, seed):
        return seed


# ---------------------------------------------------------------------------------------------- policy
def random_chunks(seed=0, scale=1.0):
    """fn(env_id, s) -> [K, C] seeded random chunk for the inference at step s."""

    def fn(env_id, s, K, C):
        g = torch.Generator().manual_seed(seed * 100_003 + env_id * 1009 + s)
        return scale * torch.randn(K, C, generator=g, dtype=torch.float64)

    return fn


def regime_chunks(seed=0, calm=0.01, noisy=1.0, period=4):
    """A smooth trajectory + noise whose scale alternates every ``period`` inference steps (varied COR)."""

    def fn(env_id, s, K, C):
        g = torch.Generator().manual_seed(seed * 100_003 + env_id * 1009 + s)
        t = torch.arange(s, s + K, dtype=torch.float64).unsqueeze(-1)
        j = torch.arange(C, dtype=torch.float64)
        scale = calm if ((s // period) + env_id) % 2 == 0 else noisy
        return torch.sin(0.1 * t + j) + scale * torch.randn(K, C, generator=g, dtype=torch.float64)

    return fn


def constant_chunks(value=0.3):
    def fn(env_id, s, K, C):
        return torch.full((K, C), value, dtype=torch.float64)

    return fn


class ChunkPolicy(TensorDictModuleBase):
    """Writes fn(env_id, step) as the chunk and counts its calls."""

    def __init__(self, fn, K, C):
        super().__init__()
        self.fn, self.K, self.C = fn, K, C
        self.in_keys = [("observation", "step"), ("observation", "env_id")]
        self.out_keys = [CHUNK]
        self.calls = 0

    def forward(self, td):
        self.calls += 1
        steps = td["observation", "step"].reshape(-1).tolist()
        ids = td["observation", "env_id"].reshape(-1).tolist()
        chunks = torch.stack([self.fn(e, s, self.K, self.C) for e, s in zip(ids, steps)])
        td.set(CHUNK, chunks.reshape(*td.batch_size, self.K, self.C).to(torch.float32))
        return td


# ---------------------------------------------------------------------------------------------- references
def act_reference(chunks, K, A):
    """ACT's temporal ensemble (imitate_episodes.py): chunk t at row t, weights exp(-0.01 i), i=0 oldest."""
    T = len(chunks)
    table = torch.zeros(T, T + K, A, dtype=torch.float64)
    filled = torch.zeros(T, T + K, dtype=torch.bool)
    out = []
    for t in range(T):
        table[t, t : t + K] = chunks[t][:, :A]
        filled[t, t : t + K] = True
        actions_for_curr_step = table[:, t][filled[:, t]]
        exp_weights = torch.exp(-0.01 * torch.arange(len(actions_for_curr_step), dtype=torch.float64))
        exp_weights = exp_weights / exp_weights.sum()
        out.append((actions_for_curr_step * exp_weights[:, None]).sum(0))
    return out


def reference_episode(fn, env_id, *, K, C, A, mode, m, cot=0.9, mced=1, mcod=10, sigma=None,
                      max_steps=20, success_at=None):
    """The paper's rules with explicit loops over the list of past chunks (DESIGN §6)."""
    sigma = torch.ones(A, dtype=torch.float64) if sigma is None else torch.as_tensor(sigma, dtype=torch.float64)
    preds, executed, skips, outer, cors = [], [], [], [], []
    t = 0
    while True:
        chunk = fn(env_id, t, K, C)
        preds = [(t, chunk)] if mode == "act_chunk" else preds + [(t, chunk)]

        def covering(u):  # oldest first
            return [c[u - s, :A] for s, c in preds if s <= u < s + K]

        nxt = covering(t + 1)
        if nxt:
            stack = torch.stack(nxt)
            dispersion = (stack.std(0, unbiased=False) / sigma).mean()
            cor = math.exp(-float(dispersion))
        else:
            cor = 0.0
        if mode == "act_te":
            n = 1
        elif mode == "act_chunk":
            n = K
        else:
            n = 1 + (min(mcod, K - 1) if (cor > cot and len(nxt) >= mced) else 0)
        done, steps = False, 0
        for i in range(n):
            cov = covering(t)
            w = torch.tensor([math.exp(-m * (len(cov) - 1 - idx)) for idx in range(len(cov))], dtype=torch.float64)
            executed.append((torch.stack(cov) * w[:, None]).sum(0) / w.sum())
            skips.append(i < n - 1)
            t += 1
            steps += 1
            done = t >= max_steps or t == success_at
            if done:
                break
        outer.append(steps)
        cors.append(cor)
        if done:
            return {"actions": executed, "skips": skips, "outer": outer, "cors": cors}


def run(transform, fn, *, K, C, A=14, max_steps=20, success_at=None, **env_kwargs):
    base = ToyEnv(action_dim=A, max_steps=max_steps, success_at=success_at, **env_kwargs)
    env = TransformedEnv(base, transform)
    policy = ChunkPolicy(fn, K, C)
    rollout = env.rollout(1000, policy)
    return base, policy, rollout


def executed_actions(base, episode=0):
    return torch.stack([a for a, _ in base.episodes[episode]]).double()


def skip_flags(base, episode=0):
    return [s for _, s in base.episodes[episode]]


# ---------------------------------------------------------------------------------------------- modes
def test_act_te_is_acts_temporal_ensemble():
    K, C, T = 5, 14, 23
    fn = random_chunks(seed=1)
    base, policy, rollout = run(SRILOffload(K, mode="act_te"), fn, K=K, C=C, max_steps=T)
    expected = act_reference([fn(0, t, K, C).float().double() for t in range(T)], K, 14)
    torch.testing.assert_close(executed_actions(base), torch.stack(expected), rtol=0, atol=1e-5)
    assert policy.calls == T == rollout.shape[0]
    assert rollout["next", "sril", "steps"].eq(1).all()
    assert rollout["next", "sril", "offloaded"].eq(0).all()
    assert not any(skip_flags(base))


def test_act_chunk_runs_each_chunk_open_loop():
    K, C, T = 4, 14, 10
    fn = random_chunks(seed=2)
    base, policy, rollout = run(SRILOffload(K, mode="act_chunk"), fn, K=K, C=C, max_steps=T)
    expected = torch.cat([fn(0, s, K, C)[: min(K, T - s)] for s in range(0, T, K)])
    torch.testing.assert_close(executed_actions(base), expected, rtol=0, atol=1e-6)
    assert policy.calls == 3  # inference at steps 0, 4, 8
    assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [4, 4, 2]
    assert rollout["next", "sril", "offloaded"].squeeze(-1).tolist() == [3, 3, 1]
    # sub-steps inside a chunk skip rendering, the last of each chunk renders; the final chunk was
    # planned for 4 steps and truncated after 2, so both of its steps were planned as skipped
    assert skip_flags(base) == [True, True, True, False] * 2 + [True, True]
    assert rollout["next", "sril", "rendered"].squeeze(-1).tolist() == [1, 1, 0]


def test_sril_with_cot_1_never_offloads_and_equals_act_te():
    K, C, T = 6, 14, 17
    for fn in (constant_chunks(), random_chunks(seed=3)):  # constant: COR = 1, not > 1
        runs = {}
        for mode in ("act_te", "sril"):
            transform = SRILOffload(K, mode=mode, m=0.2, cot=1.0, mced=1, mcod=5)
            base, policy, rollout = run(transform, fn, K=K, C=C, max_steps=T)
            runs[mode] = (executed_actions(base), policy.calls, rollout["next", "sril", "steps"])
        torch.testing.assert_close(runs["sril"][0], runs["act_te"][0], rtol=0, atol=0)
        assert runs["sril"][1] == runs["act_te"][1] == T
        assert runs["sril"][2].eq(1).all()


@pytest.mark.parametrize(
    "K, mced, mcod, cot, fn",
    [
        (6, 3, 2, 1e-6, random_chunks(seed=4)),  # COT tiny: offload as soon as mced predictions cover T+1
        (4, 1, 10, 1e-6, random_chunks(seed=5)),  # MCOD > K-1: capped by the buffered horizon
        (8, 3, 4, 0.8, regime_chunks(seed=6, noisy=0.5, period=8)),  # decisions vary with the agreement
        (5, 2, 3, 0.5, constant_chunks()),  # D = 0
    ],
)
def test_sril_matches_loop_reference(K, mced, mcod, cot, fn):
    C, T, m = 14, 31, 0.05
    sigma = torch.linspace(0.5, 2.0, 14)
    transform = SRILOffload(K, mode="sril", m=m, cot=cot, mced=mced, mcod=mcod, action_std=sigma)
    base, policy, rollout = run(transform, fn, K=K, C=C, max_steps=T)
    ref = reference_episode(fn, 0, K=K, C=C, A=14, mode="sril", m=m, cot=cot, mced=mced, mcod=mcod,
                            sigma=sigma, max_steps=T)
    torch.testing.assert_close(executed_actions(base), torch.stack(ref["actions"]), rtol=0, atol=1e-5)
    steps = rollout["next", "sril", "steps"].squeeze(-1).tolist()
    assert steps == ref["outer"]
    assert policy.calls == len(ref["outer"]) == rollout.shape[0]
    assert max(steps) <= 1 + min(mcod, K - 1)
    torch.testing.assert_close(rollout["next", "sril", "cor"].squeeze(-1).double(),
                               torch.tensor(ref["cors"], dtype=torch.float64), rtol=0, atol=1e-5)
    assert rollout["next", "sril", "offloaded"].squeeze(-1).tolist() == [s - 1 for s in steps]
    assert skip_flags(base) == ref["skips"]
    assert rollout["next", "sril", "rendered"].sum().item() == sum(not s for s in ref["skips"])
    totals = episode_totals(rollout)
    assert {k: int(v) for k, v in totals.items()} == {
        "control_steps": T,
        "policy_calls": len(steps),
        "offloaded_steps": T - len(steps),
        "rendered_frames": sum(not s for s in ref["skips"]),
    }


def test_sril_tiny_cot_offloads_once_mced_predictions_cover_next_step():
    # K=6, mced=3, mcod=2 (hand-derived): inferences at 0, 1 (T+1 covered by 1 then 2 predictions),
    # at 2 covered by 3 -> offload 2 (steps 2-4); at 5: chunks 1, 2, 5 cover 6 -> offload (5-7);
    # at 8: chunks 5, 8 cover 9 -> 1 step; at 9: chunks 5, 8, 9 -> offload (9-11); at 12: chunks
    # 8, 9, 12 -> offload, cut to steps 12-13 by the end of the episode
    K = 6
    transform = SRILOffload(K, mode="sril", cot=1e-6, mced=3, mcod=2)
    _, policy, rollout = run(transform, random_chunks(seed=7), K=K, C=14, max_steps=14)
    assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [1, 1, 3, 3, 1, 3, 2]
    assert policy.calls == 7


def test_constant_chunks_have_cor_one():
    transform = SRILOffload(4, mode="act_te")
    _, _, rollout = run(transform, constant_chunks(0.7), K=4, C=14, max_steps=6)
    cor = rollout["next", "sril", "cor"]
    torch.testing.assert_close(cor, torch.ones_like(cor), rtol=0, atol=1e-6)  # D = 0 up to float64 rounding


def test_cor_hand_computation():
    # K=4, A=2, sigma=(2, 0.5); chunks at steps 0, 1, 2 (act_te: one inference per step)
    chunks = {
        0: [[0, 0], [1, 0], [5, 5], [1, 0]],
        1: [[0, 0], [3, 1], [2, 0.5], [9, 9]],
        2: [[0, 0], [4, 1], [7, 7], [7, 7]],
    }

    def fn(env_id, s, K, C):
        return torch.tensor(chunks.get(s, chunks[2]), dtype=torch.float64)

    transform = SRILOffload(4, 2, mode="act_te", action_std=[2.0, 0.5])
    _, _, rollout = run(transform, fn, K=4, C=2, A=2, max_steps=3)
    cor = rollout["next", "sril", "cor"].squeeze(-1).tolist()
    # after inference 0, step 1 has one prediction (1, 0): std 0
    # after inference 1, step 2: (5, 5), (3, 1): std (1, 2) -> D = (1/2 + 2/0.5) / 2 = 2.25
    # after inference 2, step 3: (1, 0), (2, 0.5), (4, 1): std (sqrt(14)/3, sqrt(1/6))
    d3 = (math.sqrt(14) / 3 / 2 + math.sqrt(1 / 6) / 0.5) / 2
    assert cor == pytest.approx([1.0, math.exp(-2.25), math.exp(-d3)], abs=1e-6)
    assert math.exp(-d3) == pytest.approx(0.48673, abs=1e-5)


def test_episode_ending_mid_offload_aggregates_and_stops():
    # act_chunk, K=4: the second chunk (steps 4..7) ends at step 6 (terminated on success)
    K = 4
    base, policy, rollout = run(SRILOffload(K, mode="act_chunk"), random_chunks(), K=K, C=14,
                                max_steps=20, success_at=6)
    assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [4, 2]
    assert len(base.episodes[0]) == 6
    assert rollout["next", "reward"].squeeze(-1).tolist() == [1 + 2 + 0 + 1, 2 + 0]  # sum of t % 3
    assert rollout["next", "stage"].squeeze(-1).tolist() == [2, 2]  # max of t % 3
    assert rollout["next", "success"].squeeze(-1).tolist() == [False, True]
    assert rollout["next", "terminated"].squeeze(-1).tolist() == [False, True]
    assert rollout["next", "observation", "step"].squeeze(-1).tolist() == [4, 6]  # after the last step


def test_success_is_any_over_sub_steps():
    base, _, rollout = run(SRILOffload(4, mode="act_chunk"), random_chunks(), K=4, C=14,
                           max_steps=8, success_at=2, terminate_on_success=False)
    assert rollout["next", "success"].squeeze(-1).tolist() == [True, False]
    assert rollout["next", "observation", "last_action"][0].double().tolist() == pytest.approx(
        random_chunks()(0, 0, 4, 14)[3].tolist(), abs=1e-6)


# ---------------------------------------------------------------------------------------------- batches
def make_batch(n=2, max_steps=(9, 14), **kwargs):
    envs = [ToyEnv(max_steps=max_steps[i], env_id=i, **kwargs) for i in range(n)]
    serial = SerialEnv(n, [lambda e=e: e for e in envs])
    return envs, serial


def test_batched_envs_follow_their_own_schedules_and_reset_separately():
    K, m, cot, mced, mcod, n_outer = 6, 0.05, 0.8, 2, 3, 12
    max_steps = (8, 20)
    fn = regime_chunks(seed=8, period=6)
    envs, serial = make_batch(max_steps=max_steps)
    env = TransformedEnv(serial, SRILOffload(K, mode="sril", m=m, cot=cot, mced=mced, mcod=mcod))
    policy = ChunkPolicy(fn, K, 14)
    # env 0 finishes every 3 outer steps and auto-resets (partial "_reset") while env 1 goes on
    rollout = env.rollout(n_outer, policy, break_when_any_done=False)
    refs = [reference_episode(fn, i, K=K, C=14, A=14, mode="sril", m=m, cot=cot, mced=mced, mcod=mcod,
                              max_steps=max_steps[i]) for i in range(2)]
    assert refs[0]["outer"] == [1, 4, 3]  # the schedules differ
    assert refs[1]["outer"][:n_outer] == [1] * 10 + [4, 1]
    steps = rollout["next", "sril", "steps"].squeeze(-1)
    assert steps[0].tolist() == refs[0]["outer"] * 4
    assert steps[1].tolist() == refs[1]["outer"][:n_outer]
    assert len(envs[0].episodes) == 4  # the rollout does not reset after its last step
    for episode in range(4):  # each restarts from an empty buffer: same chunks, same actions
        torch.testing.assert_close(executed_actions(envs[0], episode), torch.stack(refs[0]["actions"]),
                                   rtol=0, atol=1e-5)
        assert skip_flags(envs[0], episode) == refs[0]["skips"]
    n_exec = sum(refs[1]["outer"][:n_outer])
    torch.testing.assert_close(executed_actions(envs[1]), torch.stack(refs[1]["actions"][:n_exec]),
                               rtol=0, atol=1e-5)
    assert skip_flags(envs[1]) == refs[1]["skips"][:n_exec]
    assert policy.calls == n_outer


def test_partial_reset_clears_only_that_envs_buffer():
    K = 5
    _, serial = make_batch(max_steps=(50, 50))
    transform = SRILOffload(K, mode="act_te")
    env = TransformedEnv(serial, transform)
    policy = ChunkPolicy(random_chunks(seed=9), K, 14)
    td = env.reset()
    for _ in range(3):
        td = env.step_mdp(env.step(policy(td)))
    before = transform._state.buf.clone()
    assert before.abs().sum(dim=(1, 2)).gt(0).all()
    td.set("_reset", torch.tensor([[True], [False]]))
    env.reset(td)
    assert transform._state.buf[0].eq(0).all()
    torch.testing.assert_close(transform._state.buf[1], before[1], rtol=0, atol=0)


@pytest.mark.parametrize("transform", [
    SRILOffload(4, mode="act_chunk"),
    SRILOffload(4, mode="sril", cot=1e-6, mced=1),  # constant chunks, mced=1: K steps per call too
])
def test_break_when_all_done_masks_finished_envs(transform):
    K = 4
    envs, serial = make_batch(max_steps=(3, 10))
    env = TransformedEnv(serial, transform)
    rollout = env.rollout(10, ChunkPolicy(constant_chunks(), K, 14), break_when_any_done=False,
                          break_when_all_done=True)
    assert len(envs[0].episodes) == 1 and len(envs[0].episodes[0]) == 3  # not stepped after its done
    assert len(envs[1].episodes[0]) == 10
    totals = episode_totals(rollout)
    assert totals["control_steps"].tolist() == [3, 10]
    assert totals["policy_calls"].tolist() == [1, 3]


def test_parallel_env():
    from torchrl.envs import ParallelEnv

    K = 4
    env = TransformedEnv(ParallelEnv(2, ToyEnv, mp_start_method="fork"), SRILOffload(K, mode="act_chunk"))
    try:
        rollout = env.rollout(2, ChunkPolicy(random_chunks(), K, 14))
        assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [[4, 4], [4, 4]]
        assert rollout["next", "observation", "step"].squeeze(-1).tolist() == [[4, 8], [4, 8]]
    finally:
        env.close()


def test_clone_has_its_own_buffers():
    t = SRILOffload(4, mode="act_te")
    env = TransformedEnv(ToyEnv(), t)
    td = env.reset()
    env.step(td.set(CHUNK, torch.ones(4, 14)))
    other = t.clone()
    assert other._state.buf is None and t._state.buf is not None


def test_collector():
    from torchrl.collectors import Collector

    K = 4
    env = TransformedEnv(ToyEnv(max_steps=7), SRILOffload(K, mode="sril", cot=1e-6, mced=1, mcod=10))
    collector = Collector(env, ChunkPolicy(constant_chunks(), K, 14), frames_per_batch=6, total_frames=6)
    batch = next(iter(collector))
    collector.shutdown()
    # each outer step runs a whole chunk (mced=1); the episode of 7 steps is 4 + 3, then a new one
    assert batch["next", "sril", "steps"].reshape(-1).tolist() == [4, 3, 4, 3, 4, 3]
    assert batch["next", "done"].reshape(-1).tolist() == [False, True] * 3


def test_transforms_before_and_after_see_control_and_outer_steps():
    from torchrl.envs import Compose, StepCounter

    K = 4
    # a transform before SRILOffload runs at every control step (sub-steps go through the parent),
    # one after it at every outer step
    env = TransformedEnv(
        ToyEnv(max_steps=12),
        Compose(StepCounter(step_count_key="control_count"), SRILOffload(K, mode="act_chunk"),
                StepCounter(step_count_key="outer_count")),
    )
    rollout = env.rollout(100, ChunkPolicy(random_chunks(), K, 14))
    assert rollout["next", "control_count"].squeeze(-1).tolist() == [4, 8, 12]
    assert rollout["next", "outer_count"].squeeze(-1).tolist() == [1, 2, 3]
    assert rollout["next", "observation", "step"].squeeze(-1).tolist() == [4, 8, 12]
    assert rollout["next", "sril", "steps"].squeeze(-1).tolist() == [4, 4, 4]


def test_real_env_specs():
    envs = pytest.importorskip("sril_trl.envs")
    env = TransformedEnv(envs.make_env("transfer_cube", obs="state", seed=0, max_steps=6),
                         SRILOffload(4, mode="sril", cot=0.01, mced=1))
    check_env_specs(env)
    assert "skip_render" not in env.full_state_spec.keys()


@pytest.mark.parametrize("mode", ["sril", "act_te", "act_chunk"])
def test_check_env_specs(mode):
    check_env_specs(TransformedEnv(ToyEnv(max_steps=5), SRILOffload(4, mode=mode, cot=0.01, mced=1)))
    _, serial = make_batch(max_steps=(5, 7))
    check_env_specs(TransformedEnv(serial, SRILOffload(4, mode=mode, cot=0.01, mced=1)))


def test_specs():
    env = TransformedEnv(ToyEnv(), SRILOffload(4, chunk_dim=28))
    assert env.full_action_spec[CHUNK].shape == (4, 28)
    assert "action" not in env.full_action_spec.keys()
    bounded = TransformedEnv(ToyEnv(), SRILOffload(4)).full_action_spec[CHUNK]
    assert isinstance(bounded, Bounded) and bounded.space.high.eq(5).all()
    assert env.full_observation_spec["sril", "steps"].dtype == torch.int64
    assert "skip_render" not in env.full_state_spec.keys()  # owned by the transform


def test_from_policy():
    class Policy:
        chunk_size, action_dim, chunk_dim = 12, 14, 28
        action_std = torch.full((14,), 0.5)

    t = SRILOffload.from_policy(Policy(), mode="sril", mcod=3)
    assert (t.chunk_size, t.action_dim, t.chunk_dim, t.mcod, t.mode) == (12, 14, 28, 3, "sril")
    torch.testing.assert_close(t._dispersion_weights, torch.full((14,), 1 / (14 * 0.5), dtype=torch.float64))
    with pytest.raises(AttributeError, match="chunk_size"):
        SRILOffload.from_policy(object())


# ---------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cot=0.0), r"cot must be in \(0, 1\]"),
        (dict(cot=1.5), r"cot must be in \(0, 1\]"),
        (dict(mcod=0), r"mcod must be >= 1"),
        (dict(mced=5), r"mced must be in \[1, 4\]"),
        (dict(mced=0), r"mced must be in \[1, 4\]"),
        (dict(mode="fast"), r"unknown mode 'fast'"),
        (dict(action_std=[1.0] * 13), r"action_std must have cor_dims=14 \(or action_dim=14\) values"),
        (dict(action_std=[1.0] * 13 + [0.0]), r"action_std must be finite and > 0"),
        (dict(chunk_dim=7), r"chunk_dim must be >= 14"),
        (dict(m=float("nan")), r"m must be finite"),
        (dict(m=-20.0), r"m=-20.0 with chunk_size=4 .* use m >= -16.7"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SRILOffload(4, **kwargs)


def test_bad_chunks():
    env = TransformedEnv(ToyEnv(), SRILOffload(4))
    td = env.reset()
    with pytest.raises(ValueError, match=r"\('vla_action', 'chunk'\).*\[4, 14\].*got \[5, 14\]"):
        env.step(td.clone().set(CHUNK, torch.zeros(5, 14)))
    with pytest.raises(KeyError, match=r"\('vla_action', 'chunk'\)"):
        env.step(td.clone())
    for bad in (float("nan"), float("inf")):
        chunk = torch.zeros(4, 14)
        chunk[2, 3] = bad
        with pytest.raises(ValueError, match="NaN/inf"):
            env.step(td.clone().set(CHUNK, chunk))
    with pytest.raises(ValueError, match=r"env action 'action' has shape \[14\], expected .* \[7\]"):
        TransformedEnv(ToyEnv(), SRILOffload(4, 7)).full_action_spec
