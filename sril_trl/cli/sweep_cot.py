"""``sril sweep-cot``: success and time against the cognitive offloading threshold (paper Fig. 5)."""
from __future__ import annotations

from pathlib import Path

from sril_trl.cli.eval import add_offload_arguments, offload_kwargs


def register(sub) -> None:
    p = sub.add_parser("sweep-cot", help="success and time against COT for one checkpoint (Fig. 5)")
    p.add_argument("--run", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--cots", default="0.3,0.5,0.7,0.8,0.9,0.95,1.0", help="comma-separated COT values")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=200_000, help="first episode seed (validation seeds)")
    p.add_argument("--out", default="runs/sweep_cot", help="folder for sweep.json and sweep.png")
    add_offload_arguments(p)
    p.set_defaults(func=run)


def plot_sweep(points: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cots = [p["cot"] for p in points]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(cots, [p["success_rate"] for p in points], "o-", color="tab:green", label="success rate")
    ax.set_xlabel("COT")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.05)
    ax2 = ax.twinx()
    def times(key):
        return [float("nan") if p[key] is None else p[key] for p in points]

    ax2.plot(cots, times("loop_time_s"), "s--", color="tab:blue", label="loop time (s)")
    ax2.plot(cots, times("robot_time_s"), "^:", color="tab:orange", label="robot time (s)")
    ax2.set_ylabel("time to success (s)")
    fig.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(args) -> int:
    from sril_trl.data.demos import atomic_write_json
    from sril_trl.evaluation import sweep_cot
    from sril_trl.modules import load_policy

    cots = [float(c) for c in args.cots.split(",") if c]
    kwargs = offload_kwargs(args)
    kwargs.pop("cot", None)
    policy = load_policy(args.run, task=args.task)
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
