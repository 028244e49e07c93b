"""Human-style demos (slowed, paused, hesitant) and the stages of benchmarks/human_lerobot_flow.py at tiny size."""

import numpy as np
import pytest
import torch
from benchmark_scripts import load_benchmark

from sril_trl import keys
from sril_trl.data import load_episodes, load_meta
from sril_trl.data.human_style import humanize_targets, record_human_style_demos
from sril_trl.transforms import IdleRemoval
from sril_trl.transforms.idle import still_steps


def expert_like(T=200):
    t = np.linspace(0, 1, T)[:, None]
    traj = np.sin(2 * np.pi * t * (1 + np.arange(14)) / 7)
    traj[:, [6, 13]] = (t > 0.5).astype(float)  # the grippers switch once: a phase boundary
    return traj


def test_humanize_is_seeded_and_as_long_as_asked():
    traj = expert_like()
    a, info_a = humanize_targets(traj, np.random.default_rng(3), slowdown=1.8, pauses=(2, 2))
    b, info_b = humanize_targets(traj, np.random.default_rng(3), slowdown=1.8, pauses=(2, 2))
    c, _ = humanize_targets(traj, np.random.default_rng(4), slowdown=1.8, pauses=(2, 2))
    assert np.array_equal(a, b) and info_a == info_b and not np.array_equal(a[: len(c)], c[: len(a)])
    assert len(a) == round(199 * 1.8) + 1 + info_a["pause_steps"]
    assert len(info_a["pauses"]) == 2 and np.allclose(a[-1], traj[-1], atol=0.02)
    # the pauses hold the target exactly; IdleRemoval removes all but the first still step of each
    for pause in info_a["pauses"]:
        held = a[pause["start"]:pause["start"] + pause["steps"] + 1]
        assert (held == held[0]).all()
    still = still_steps(a, 1e-5, 1e-5)
    assert still.sum() == info_a["pause_steps"]


def test_pause_at_a_phase_boundary():
    traj = expert_like()
    _, info = humanize_targets(traj, np.random.default_rng(0), pauses=1, hesitation=0.0, noise=0.0)
    onset = int(np.flatnonzero(np.abs(np.diff(traj[:, 6])) > 0)[0])
    assert abs(info["pauses"][0]["source_step"] - onset) <= 1


@pytest.mark.parametrize("kwargs, message", [
    ({"slowdown": 0.5}, "slowdown must be a number >= 1, got 0.5"),
    ({"pauses": (3, 1)}, "pauses must be a number or a (low, high) pair with 0 <= low <= high, got (3, 1)"),
    ({"pauses": 1.5}, "pauses must be an integer or a (low, high) pair of integers, got 1.5"),
    ({"pause_s": (-1, 1)}, "pause_s must be a number or a (low, high) pair with 0 <= low <= high, got (-1, 1)"),
    ({"hesitation": 1.0}, "hesitation must be in [0, 1), got 1.0"),
    ({"noise": -0.1}, "noise must be a number >= 0 (rad), got -0.1"),
])
def test_bad_settings(kwargs, message, tmp_path):
    with pytest.raises(ValueError) as err:
        humanize_targets(expert_like(), np.random.default_rng(0), **kwargs)
    assert str(err.value) == message
    with pytest.raises(ValueError) as err:  # refused before anything is recorded
        record_human_style_demos("transfer_cube", 1, tmp_path / "d", obs="state", **kwargs)
    assert str(err.value) == message and not (tmp_path / "d").exists()


def _flow():
    return load_benchmark("human_lerobot_flow")


@pytest.fixture(scope="module")
def flow_data(tmp_path_factory):
    """Stages 1-4 of the flow: 1 human-style pixel demo at 24x32, via a plain LeRobot folder, idle+stride3."""
    flow = _flow()
    work = tmp_path_factory.mktemp("flow") / "work"
    args = flow.parse_args(["--smoke", "--work", str(work), "--image-size", "24x32"])
    args.cfg.update(demos=1, image_size=(24, 32))
    return flow, args, flow.stage_data(args)


def test_recorded_demo(flow_data):
    from sril_trl.envs.experts import ee_rollout

    _, _, paths = flow_data
    meta = load_meta(paths["human"])
    demo = load_episodes(paths["human"])[:]
    info = meta["human_style"]["demos"][0]
    assert meta["style"] == "human" and meta["obs"] == "pixels" and meta["human_style"]["slowdown"] == 1.5
    assert demo.shape[0] == info["length"] == round(399 * 1.5) + 1 + info["pause_steps"]
    assert bool((demo["next", "stage"] >= 4).any())  # kept demos succeed
    assert demo["observation", "image", "top"].shape[1:] == (3, 24, 32)
    # reproducible: the recorded targets are the humanized expert of the demo's seed
    traj, _, _ = ee_rollout("transfer_cube", info["seed"])
    targets, _ = humanize_targets(traj, np.random.default_rng([info["seed"], 0x48554D]), slowdown=1.5)
    assert torch.allclose(demo["action"], torch.as_tensor(targets, dtype=torch.float32))


def test_pauses_removed_after_the_lerobot_round_trip(flow_data):
    _, _, paths = flow_data
    info = load_meta(paths["human"])["human_style"]["demos"][0]
    imported = load_episodes(paths["raw"])[:]
    assert not imported[keys.ENV_STATE].any()  # no object state came through the plain LeRobot folder
    kept = IdleRemoval().indices(imported).tolist()
    removed = set(range(imported.shape[0])) - set(kept)
    expected = {p["start"] + k for p in info["pauses"] if p["steps"] >= 5 for k in range(2, p["steps"] + 1)}
    assert removed == expected
    fast = load_meta(paths["idle+stride3"])["downsample"]
    assert fast["params"]["method"] == "idle+stride3" and fast["kept"] == len(range(0, len(kept), 3)) + (
        (len(kept) - 1) % 3 != 0)


def test_table(flow_data):
    flow, _, _ = flow_data
    rows = [flow._row("ACT", {"success_rate": 0.9, "success_ci95": [0.8, 0.95], "steps_mean": 400.0,
                              "robot_time_s": 8.0, "policy_calls_mean": 400.0}, None, 10.0)]
    rows.append(flow._row("SRIL", {"success_rate": 0.88, "success_ci95": [0.77, 0.94], "steps_mean": 100.0,
                                   "robot_time_s": 2.0, "policy_calls_mean": 20.0}, {"robot_time_s": 8.0}, 10.0))
    assert rows[1]["vs_act_raw"] == 0.25 and rows[1]["vs_human"] == 0.2
    table = flow.markdown(rows)
    assert "| SRIL | 88.0% | 77-94% | 100 | 2.00s | 20 | 0.25x | 0.20x |" in table


def test_the_flow_defaults_to_the_recorded_data_recipe_of_its_servos():
    flow = _flow()
    assert flow.parse_args(["--gains", "stock"]).methods == ["idle+stride2"]
    assert flow.parse_args([]).methods == ["idle+stride3"]  # the default servos: high
    assert flow.parse_args(["--gains", "stock", "--methods", "idle+stride3,stride4"]).methods == ["idle+stride3",
                                                                                                 "stride4"]
