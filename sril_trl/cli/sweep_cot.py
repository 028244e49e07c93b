"""``sril sweep-cot``: success and time against the cognitive offloading threshold (paper Fig. 5)."""
from __future__ import annotations

from pathlib import Path

from sril_trl.cli.common import comma_list, positive_int
from sril_trl.cli.eval import add_offload_arguments, offload_kwargs
from sril_trl.cli.train import add_sampler_arguments, apply_sampler_arguments


def register(sub) -> None:
    p = sub.add_parser("sweep-cot", help="success and time against COT for one checkpoint (Fig. 5)")
    p.add_argument("--run", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--cots", type=comma_list(float, "--cots"), default="0.3,0.5,0.7,0.8,0.9,0.95,1.0",
                   help="comma-separated COT values")
    p.add_argument("--episodes", type=positive_int, default=20, help="episodes per COT")
    p.add_argument("--seed", type=int, default=200_000, help="first episode seed (validation seeds)")
    p.add_argument("--out", default="runs/sweep_cot", help="folder for sweep.json and sweep.png")
    add_offload_arguments(p)
    add_sampler_arguments(p)
    p.set_defaults(func=run)


def plot_sweep(points: list[dict], path: Path, title: str) -> Path:
    """Success rate, and policy calls and time to success, against COT (paper Fig. 5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key):
        return [float("nan") if p[key] is None else p[key] for p in points]

    cots = [p["cot"] for p in points]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
    ax1.plot(cots, series("success_rate"), "o-", color="tab:green")
    ax1.set(xlabel="COT", ylabel="success rate", ylim=(0, 1.05), title="success")
    ax2.plot(cots, series("policy_calls_mean"), "o-", color="tab:red", label="policy calls")
    ax2.set(xlabel="COT", ylabel="policy calls per successful episode", title="inference vs time")
    ax3 = ax2.twinx()
    ax3.plot(cots, series("loop_time_s"), "s--", color="tab:blue", label="loop time (s)")
    ax3.plot(cots, series("robot_time_s"), "^:", color="tab:orange", label="robot time (s)")
    ax3.set_ylabel("time to success (s)")
    ax3.set_ylim(bottom=0)
    fig.legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(args) -> int:
    from sril_trl.data.demos import atomic_write_json
    from sril_trl.evaluation import sweep_cot
    from sril_trl.modules import load_policy

    cots = args.cots
    kwargs = offload_kwargs(args)
    kwargs.pop("cot", None)
    policy = apply_sampler_arguments(load_policy(args.run, task=args.task), args)
    points = sweep_cot(policy, args.task, cots, episodes=args.episodes, seed=args.seed, **kwargs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json({"run": args.run, "task": args.task, "points": points}, out / "sweep.json")
    plot_sweep(points, out / "sweep.png", f"{args.task}: SRIL against COT")
    print("| COT | success | steps | robot time (s) | loop time (s) | policy calls |")
    print("|---:|---:|---:|---:|---:|---:|")
    for p in points:
        p = {k: (float("nan") if v is None else v) for k, v in p.items()}
        print(f"| {p['cot']} | {100 * p['success_rate']:.0f}% | {p['steps_mean']:.0f} | {p['robot_time_s']:.2f} | "
              f"{p['loop_time_s']:.2f} | {p['policy_calls_mean']:.0f} |")
    return 0
