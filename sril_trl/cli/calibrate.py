"""``sril calibrate``: choose COT (and MCOD) for a checkpoint on validation seeds (RUN/calibration.json)."""
from __future__ import annotations

from sril_trl.cli.common import comma_list, positive_int
from sril_trl.cli.common import add_gains_argument

_floats = comma_list(float, "--cots")
_ints = comma_list(int, "--mcods")


def register(sub) -> None:
    from sril_trl.evaluation.calibrate import DEFAULT_COTS, VALIDATION_SEED

    p = sub.add_parser("calibrate", help="pick COT/MCOD on validation seeds (fewest calls within 2 points of act_te)")
    p.add_argument("--run", required=True, help="run directory of the checkpoint (calibration.json goes there)")
    p.add_argument("--task", required=True)
    p.add_argument("--cots", type=_floats, default=list(DEFAULT_COTS), help="COT values (default %(default)s)")
    p.add_argument("--mcods", type=_ints, default=[10], help="MCOD values (default %(default)s)")
    p.add_argument("--episodes", type=positive_int, default=20, help="validation episodes per setting (default %(default)s)")
    p.add_argument("--seed", type=int, default=VALIDATION_SEED, help="first validation seed (default %(default)s)")
    p.add_argument("--tolerance", type=float, default=0.02,
                   help="allowed success drop against act_te (default %(default)s = 2 points)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="episode step limit (default: the task's)")
    add_gains_argument(p, default=None, help_text="servos (default: the checkpoint's)")
    p.set_defaults(func=run)


def run(args) -> int:
    from sril_trl.evaluation.calibrate import calibrate
    from sril_trl.modules import load_policy

    policy = load_policy(args.run, task=args.task)
    result = calibrate(policy, args.task, run=args.run, cots=args.cots, mcods=args.mcods, episodes=args.episodes,
                       seed=args.seed, tolerance=args.tolerance, gains=args.gains, progress=True,
                       max_steps=args.max_steps)
    ref = result["reference_act_te"]
    print(f"{args.run}: cot {result['cot']}, mcod {result['mcod']} -> success "
          f"{100 * result['chosen']['success_rate']:.0f}% at {result['chosen']['policy_calls_mean']:.1f} calls per "
          f"episode (act_te: {100 * ref['success_rate']:.0f}% at {ref['policy_calls_mean']:.1f}); "
          f"written to {args.run}/calibration.json")
    return 0
