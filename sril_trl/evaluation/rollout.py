"""Serial evaluation: seeded rollouts of a chunk policy through ``TransformedEnv(env, SRILOffload(...))``.

The bottom layer of the evaluation: :func:`evaluate` here runs every episode in this process (inside a
``torch.distributed`` job, every world-size-th one on each rank). :mod:`~sril_trl.evaluation.sharded` runs it on
several local processes, and :func:`sril_trl.evaluation.evaluate` (:mod:`~sril_trl.evaluation.api`), the public
entry point, picks one of the two; this module imports neither.

Examples:
    >>> from sril_trl.evaluation.rollout import evaluate
    >>> from sril_trl.modules import make_policy
    >>> policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1).eval()
    >>> report = evaluate(policy, "transfer_cube", "act_chunk", episodes=1, max_steps=10, progress=False)
    >>> report["summary"]["episodes"], report["episodes"][0]["control_steps"], report["episodes"][0]["policy_calls"]
    (1, 10, 2)
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv
from tqdm.auto import tqdm

from sril_trl import distributed, keys
from sril_trl.errors import UserError
from sril_trl.envs import ServoGains, get_task, make_env
from sril_trl.evaluation.metrics import EpisodeResult, aggregate, loop_time
from sril_trl.evaluation.rows import VARIANTS
from sril_trl.transforms.latency import MEASURED
from sril_trl.transforms.offload import SRILOffload, episode_totals
from sril_trl.versions import software_versions

__all__ = ["VARIANTS", "TimedPolicy", "policy_gains", "make_eval_env", "run_episode", "evaluate",
           "EvaluationError"]


class EvaluationError(UserError, RuntimeError):
    """Every episode of an evaluation failed (a policy or simulator error, not a task failure)."""

logger = logging.getLogger(__name__)

POLICY_TIME_KEY = keys.POLICY_TIME


class TimedPolicy(TensorDictModuleBase):
    """Runs ``policy`` without gradients and writes its wall time (s) to ``("timing", "policy_s")``
    (what ``SRILOffload(delay="measured")`` reads). ``clock``: the time source in seconds, called before
    and after each call (default ``time.perf_counter``; tests pass a fake one)."""

    def __init__(self, policy, clock=time.perf_counter):
        super().__init__()
        self.policy = policy
        self.clock = clock
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys) + [POLICY_TIME_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = self.clock()
        with torch.no_grad():
            out = self.policy(tensordict)
        out.set(POLICY_TIME_KEY, torch.full((*out.batch_size, 1), float(self.clock() - start)))
        return out


#: policy settings copied into every evaluation report (the sampler decides a diffusion policy's results)
REPORTED_POLICY_CONFIG = ("preset", "obs", "chunk_size", "sampler", "inference_steps")


def policy_gains(policy, gains=None) -> ServoGains:
    """``gains`` if given, else the servos the policy was trained for (``policy.gains``), else stock."""
    return ServoGains.resolve(gains if gains is not None else getattr(policy, "gains", None))


def make_eval_env(policy, task: str, variant: str, *, max_steps: int | None = None,
                  video_size: tuple[int, int] | None = None, gains=None, feedforward: bool = False,
                  **offload_kwargs) -> TransformedEnv:
    """The policy's env (its observation config, servos :func:`policy_gains`) wrapped in the variant's
    :class:`SRILOffload`. ``feedforward``: execute the chunk's velocities too (``control="joint_velocity"``;
    a policy whose chunks hold positions and velocities, the ``sril`` preset)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {sorted(VARIANTS)}")
    config = policy.config
    obs, cameras, size = config["obs"], tuple(config["cameras"]), tuple(config["image_size"])
    if video_size is not None and obs == "state":
        # a state policy ignores the images: render them only for the video
        obs, cameras, size = "pixels", ("top",), video_size
    if feedforward:
        if getattr(policy, "chunk_dim", 0) < 2 * keys.ACTION_DIM:
            raise ValueError(f"feedforward needs chunks of positions and velocities ({2 * keys.ACTION_DIM} dims, "
                             f"the sril preset); this policy's have {getattr(policy, 'chunk_dim', None)}")
        offload_kwargs = {"action_dim": 2 * keys.ACTION_DIM, **offload_kwargs}
    env = make_env(task, obs=obs, cameras=cameras, image_size=size, max_steps=max_steps,
                   gains=policy_gains(policy, gains), control="joint_velocity" if feedforward else "joint")
    return TransformedEnv(env, SRILOffload.from_policy(policy, mode=VARIANTS[variant], **offload_kwargs))


def run_episode(env: TransformedEnv, policy: TimedPolicy, seed: int) -> tuple[EpisodeResult, TensorDictBase | None]:
    """One seeded episode; a simulator or policy fault fails this episode only."""
    env.set_seed(seed)
    seed_policy = getattr(policy.policy, "set_seed", None)
    if seed_policy is not None:  # stochastic policies (diffusion) sample reproducibly per episode
        seed_policy(seed)
    start = time.perf_counter()
    try:
        rollout = env.rollout(env.base_env.max_steps, policy=policy, break_when_any_done=True)
    except Exception as err:  # noqa: BLE001 - one bad episode must not end the evaluation
        logger.warning("episode seed %d failed: %s: %s", seed, type(err).__name__, err)
        return EpisodeResult(seed, False, 0, 0, 0, 0, 0, time.perf_counter() - start, 0.0,
                             fault=True, error=f"{type(err).__name__}: {err}"), None
    wall = time.perf_counter() - start
    totals = {k: int(v) for k, v in episode_totals(rollout).items()}
    steps = rollout["next", "sril", "steps"].reshape(-1)
    compute = rollout.get(POLICY_TIME_KEY).reshape(-1)
    cor = rollout["next", "sril", "cor"].reshape(-1)
    delays = rollout.get(("next", "sril", "delay"), None)  # a delayed SRILOffload (delay != 0)
    delays = None if delays is None else delays.reshape(-1).tolist()
    extra = {k: totals[k] for k in ("held_steps", "delay_steps") if k in totals}
    result = EpisodeResult(
        seed=seed,
        success=bool(rollout["next", keys.SUCCESS].any()),
        max_stage=int(rollout["next", keys.STAGE].max()),
        control_steps=totals["control_steps"],
        policy_calls=totals["policy_calls"],
        offloaded_steps=totals["offloaded_steps"],
        rendered_frames=totals["rendered_frames"] + int(env.base_env.cameras != ()),
        wall_s=wall,
        loop_time_s=loop_time(compute.tolist(), steps.tolist(), delays=delays),
        fault=bool(rollout["next", "fault"].any()),
        cor_mean=float(cor.mean()),
        extra=extra,
    )
    return result, rollout


def _save_video(rollout: TensorDictBase, path: Path, camera: str = "top") -> Path:
    import imageio.v2 as imageio

    frames = rollout["next", "observation", "image", camera]  # [T, 3, H, W], one per outer step
    steps = rollout["next", "sril", "steps"].reshape(-1).tolist()
    # repeat each frame for the control steps it stands for, so the video plays in robot time
    video = [f.permute(1, 2, 0).numpy() for f, n in zip(frames, steps) for _ in range(int(n))]
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, video, fps=int(round(1 / keys.DT)) if path.suffix == ".mp4" else 25)
    return path


def evaluate(
    policy,
    task: str,
    variant: str,
    *,
    episodes: int = 50,
    seed: int = 100_000,
    max_steps: int | None = None,
    video: str | Path | None = None,
    progress: bool = True,
    gains=None,
    feedforward: bool = False,
    workers: int = 1,
    **offload_kwargs,
) -> dict | None:
    """Evaluate ``policy`` on ``episodes`` seeded episodes (seeds ``seed .. seed + episodes - 1``), serially.

    ``gains``: the servos (:class:`~sril_trl.envs.control.ServoGains`), default the policy's own
    (``policy.gains``, saved with its checkpoint), else stock. ``feedforward``: see :func:`make_eval_env`.
    ``offload_kwargs`` go to :class:`SRILOffload`, e.g. ``delay=4, execution="async"`` (an inference delay,
    :mod:`sril_trl.transforms.latency`; ``delay="measured"`` warms the policy up with one call first).

    Returns ``{"task", "variant", "offload", "policy", "gains" (the servos run on), "train_data" (the servos of
    the training observations and whether they were recorded or re-simulated, from the checkpoint),
    "weights_sha256" (:func:`sril_trl.distributed.fingerprint` of the policy's parameters), "software" (the
    versions of the simulator and the libraries, :func:`sril_trl.versions.software_versions`),
    "max_steps" (the step limit, the task's own unless ``max_steps`` is given), "seeds", "episodes":
    [per-episode dicts], "summary"}``;
    see :func:`sril_trl.evaluation.metrics.aggregate` for the summary fields. ``video`` saves the first
    episode as MP4/GIF (rendered from the ``top`` camera; offloaded steps repeat the last frame).

    An episode whose rollout raises fails alone (``error`` in its entry); when every episode raises,
    :class:`EvaluationError` (with the first error) is raised instead of a report.

    Inside a ``torch.distributed`` job (``torchrun``) every rank calls this, runs every world-size-th seed and
    rank 0 returns the report of all of them (the others None). Each episode keeps its seed, so the episodes
    are those of a serial run. ``workers`` must be 1 here: local worker processes are
    :func:`sril_trl.evaluation.evaluate`'s (``workers=N``).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    if workers != 1:
        raise ValueError(f"rollout.evaluate is serial (workers={workers!r}); sril_trl.evaluation.evaluate runs "
                         "the episodes on local worker processes")
    task_obj = get_task(task)
    policy_task = getattr(policy, "task", None)
    if policy_task is not None and policy_task != task:
        raise ValueError(f"the policy was trained for task {policy_task!r}, not {task!r}")
    video = Path(video) if video else None
    gains = policy_gains(policy, gains)
    env = make_eval_env(policy, task, variant, max_steps=max_steps,
                        video_size=(240, 320) if video else None, gains=gains, feedforward=feedforward,
                        **offload_kwargs)
    timed = TimedPolicy(policy.eval())
    if offload_kwargs.get("delay") == MEASURED:
        # the first forward pass pays one-off costs (allocation, lazy init) that a robot pays before it starts
        timed(env.reset())
    results = []
    share = f" (rank 0 of {distributed.world_size()})" if distributed.world_size() > 1 else ""
    bar = tqdm(distributed.shard(range(episodes)), desc=f"eval {task} {variant}{share}",
               disable=not progress or not distributed.is_main())
    for i in bar:
        result, rollout = run_episode(env, timed, seed + i)
        results.append(result)
        if video is not None and i == 0 and rollout is not None:
            _save_video(rollout, video)
        bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
    offload = env.transform.config
    limit = env.base_env.max_steps
    env.close()
    if distributed.world_size() > 1:  # every rank's episodes, in seed order, on rank 0
        shares = distributed.gather_to_main(results)
        if shares is None:
            return None
        results = sorted((r for part in shares for r in part), key=lambda r: r.seed)
    if all(r.error is not None for r in results):
        raise EvaluationError(
            f"all {episodes} evaluation episodes of {task}/{variant} failed with an error; the first "
            f"(seed {results[0].seed}): {results[0].error}"
        )
    return {
        "task": task,
        "variant": variant,
        "offload": offload,
        "policy": {k: policy.config[k] for k in REPORTED_POLICY_CONFIG if k in policy.config},
        "gains": {"name": gains.name, **gains.to_dict()},
        # the servos its training observations come from, and whether recorded or re-simulated on them
        "train_data": getattr(policy, "train_data", None),
        # which weights ran: a cache at the same checkpoint path is not reused for others (store.cached_report)
        "weights_sha256": distributed.fingerprint(policy),
        "software": software_versions(),  # the simulator's version changes the episodes
        "feedforward": feedforward,
        "max_steps": limit,  # the step limit every episode ran under
        "seeds": [seed, seed + episodes - 1],
        "episodes": [r.to_dict() for r in results],
        "summary": aggregate(results, task_obj.columns),
    }
