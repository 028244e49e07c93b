"""Per-control-step overhead of :class:`~sril_trl.transforms.offload.SRILOffload` vs a bare env step.

Times, in one run and interleaved (to share the machine's noise), ``env.step`` + ``env.step_mdp`` of
the bare state-mode env with a fixed action, and of ``TransformedEnv(env, SRILOffload(...))`` with a
fixed chunk written by a dummy policy (the policy costs nothing, so the difference is the transform's
bookkeeping plus TorchRL's ``TransformedEnv`` layer). Rows:

* ``TransformedEnv, no transform``: TorchRL's own wrapper layer, for reference;
* ``act_te``: one ensembled step per call (the full overhead, paid at every control step);
* ``sril (never offloads)``: sril mode with ``cot=1.0``: decision logic included, never offloads;
* ``sril (offloading)``: sril mode on constant chunks (COR = 1): control steps per outer step > 1,
  so the per-control-step cost is amortized (offloaded sub-steps skip the outer step and the policy).

Uses ``sril_trl.envs.make_env("transfer_cube", obs="state")`` when importable, else a toy env
(labelled as such; its step is far cheaper than a MuJoCo step, so its overhead % is not the target's).

Usage::

    python benchmarks/offload_overhead.py [--env auto|real|toy] [--steps 400] [--repeats 5] [--chunk-size 100] [--wall]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from sril_trl.transforms.offload import SRILOffload

CHUNK = ("vla_action", "chunk")


class ToyStateEnv(EnvBase):
    """Stand-in env (14-dim action, state obs, skip_render input), used only when the real one is missing."""

    def __init__(self):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(qpos=Unbounded((14,)), last_action=Unbounded((14,))),
            rendered=Binary(n=1, dtype=torch.bool),
        )
        self.state_spec = Composite(skip_render=Binary(n=1, dtype=torch.bool))
        self.action_spec = Bounded(-5.0, 5.0, (14,))
        self.reward_spec = Unbounded((1,))
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool),
            terminated=Categorical(2, (1,), dtype=torch.bool),
            truncated=Categorical(2, (1,), dtype=torch.bool),
        )

    def _out(self, action):
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            {"observation": {"qpos": action, "last_action": action}, "rendered": false,
             "reward": torch.zeros(1), "done": false, "terminated": false, "truncated": false}, [])

    def _reset(self, tensordict=None, **kwargs):
        return self._out(torch.zeros(14)).exclude("reward").set("skip_render", torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        return self._out(tensordict["action"].clone())

    def _set_seed(self, seed):
        return seed


def make_base(which: str):
    if which in ("auto", "real"):
        try:
            from sril_trl.envs import make_env

            return make_env("transfer_cube", obs="state", seed=0, max_steps=10**9), "transfer_cube (state)"
        except ImportError:
            if which == "real":
                raise
    return ToyStateEnv(), "TOY env (not MuJoCo: overhead % is not comparable to the target)"


def time_loop(env, td, key, value, steps: int, clock=time.thread_time) -> tuple[float, int]:
    """Seconds for ``steps`` outer steps and the number of control steps they executed."""
    control = 0
    start = clock()
    for _ in range(steps):
        td.set(key, value)
        td = env.step(td)
        diag = td.get(("next", "sril", "steps"), None)
        control += 1 if diag is None else int(diag)
        if bool(td["next", "done"]):
            td = env.reset()
        else:
            td = env.step_mdp(td)
    return clock() - start, control


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", choices=("auto", "real", "toy"), default="auto")
    parser.add_argument("--steps", type=int, default=400, help="outer steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk-size", type=int, default=100)
    parser.add_argument("--wall", action="store_true",
                        help="wall-clock time (default: this thread's CPU time, robust to a shared machine)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    K = args.chunk_size
    clock = time.perf_counter if args.wall else time.thread_time

    base, label = make_base(args.env)
    td0 = base.reset()
    hold = td0["observation", "last_action"].clone()
    chunk = hold.expand(K, 14).clone()
    configs = {
        "bare env": (base, "action", hold),
        "TransformedEnv, no transform": (TransformedEnv(base), "action", hold),
        "act_te": (TransformedEnv(base, SRILOffload(K, mode="act_te")), CHUNK, chunk),
        "sril (never offloads)": (TransformedEnv(base, SRILOffload(K, mode="sril", cot=1.0)), CHUNK, chunk),
        "sril (offloading)": (TransformedEnv(base, SRILOffload(K, mode="sril")), CHUNK, chunk),
    }
    results = {name: [] for name in configs}
    control_per_outer = {}
    for name, (env, key, value) in configs.items():  # warm-up
        time_loop(env, env.reset(), key, value, 20, clock)
    for _ in range(args.repeats):
        for name, (env, key, value) in configs.items():
            seconds, control = time_loop(env, env.reset(), key, value, args.steps, clock)
            results[name].append(1e3 * seconds / control)
            control_per_outer[name] = control / args.steps

    bare = statistics.median(results["bare env"])
    clock_name = "wall-clock" if args.wall else "thread CPU time"
    print(f"env: {label}; K = {K}; {args.steps} outer steps x {args.repeats} repeats, "
          f"median {clock_name} per control step (env.step + step_mdp)")
    print(f"{'config':<30}{'ms/control step':>16}{'ctrl steps/call':>17}{'vs bare':>10}")
    for name, values in results.items():
        ms = statistics.median(values)
        overhead = "" if name == "bare env" else f"{100 * (ms - bare) / bare:+.1f}%"
        print(f"{name:<30}{ms:>16.4f}{control_per_outer[name]:>17.2f}{overhead:>10}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
