"""Fast execution: servo gains, velocity feed-forward, demo acceleration methods, calibration, bench rows."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl.data import load_meta, record_demos, save_demos
from sril_trl.data.accelerate import downsample_dataset, make_accelerator
from sril_trl.data.synthetic import synthetic_dataset, synthetic_episode
from sril_trl.envs import ServoGains, make_env, parse_gains
from sril_trl.envs.scene import compile_physics
from sril_trl.evaluation import evaluate
from sril_trl.evaluation.bench import BenchConfig, markdown_table, row_key, row_name, run_bench
from sril_trl.evaluation.calibrate import calibrate, choose, load_calibration
from sril_trl.modules import load_policy, make_policy
from sril_trl.train import TrainConfig, train
from sril_trl.transforms import EntropyDownsample, SPAMDownsample, SRILOffload, StrideDownsample
from sril_trl.transforms.entropy import smooth_labels

ARM = [0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13]  # actuator ids of the arm joints (fingers: 6, 7, 14, 15)
FINGERS = [6, 7, 14, 15]


# ---------------------------------------------------------------------- servo gains
def test_high_gains_scale_kp_bias_damping_and_force_consistently():
    stock = make_env("transfer_cube", gains="stock").physics.model
    high = make_env("transfer_cube", gains="high").physics.model
    kp0, kp = stock.actuator_gainprm[:, 0], high.actuator_gainprm[:, 0]
    np.testing.assert_allclose(kp[ARM], 3 * kp0[ARM])
    np.testing.assert_allclose(kp[FINGERS], 3 * kp0[FINGERS])
    np.testing.assert_allclose(high.actuator_biasprm[:, 1], -kp)  # still a PD around the target
    np.testing.assert_allclose(high.actuator_biasprm[:, 2], -0.01 * kp)  # kv = damping x kp
    np.testing.assert_allclose(high.actuator_forcerange, 3 * stock.actuator_forcerange)
    assert list(kp0[ARM[:6]]) == [800, 1600, 800, 10, 50, 20] and (stock.actuator_biasprm[:, 2] == 0).all()
    custom = make_env("transfer_cube", gains={"arm": 2, "gripper": 1.5}).physics.model
    np.testing.assert_allclose(custom.actuator_gainprm[ARM, 0], 2 * kp0[ARM])
    np.testing.assert_allclose(custom.actuator_gainprm[FINGERS, 0], 1.5 * kp0[FINGERS])
    np.testing.assert_allclose(custom.actuator_forcerange, stock.actuator_forcerange)


def test_stock_gains_are_bit_identical_to_the_scene():
    env = make_env("bimanual_insertion", gains="stock", seed=3)
    scene = compile_physics(env.task.build_spec("joint")).model
    for name in ("actuator_gainprm", "actuator_biasprm", "actuator_forcerange", "actuator_ctrlrange"):
        assert np.array_equal(getattr(env.physics.model, name), getattr(scene, name)), name
    default = make_env("bimanual_insertion", seed=3)
    a, b = env.rollout(15, break_when_any_done=False), default.rollout(15, break_when_any_done=False)
    assert env.gains.is_stock
    # same seeded random actions (rollout samples from the spec with torch's RNG): same states
    torch.manual_seed(0)
    a = env.rollout(15, break_when_any_done=False)
    torch.manual_seed(0)
    b = default.rollout(15, break_when_any_done=False)
    assert torch.equal(a["next", "observation", "qpos"], b["next", "observation", "qpos"])


@pytest.mark.parametrize("gains, message", [
    ({"kp": 3}, r"unknown gains keys \['kp'\]; expected some of \['arm', 'gripper', 'damping', 'force', 'boost', "
                r"'boost_clip', 'boost_gripper'\]"),
    ({"boost": -1}, r"gains 'boost' must be a finite number >= 0, got -1"),
    ({"boost": 1, "boost_clip": 0}, r"gains 'boost_clip' must be a finite number > 0, got 0"),
    ({"arm": -1}, r"gains 'arm' must be a finite number > 0, got -1"),
    ({"damping": -0.1}, r"gains 'damping' must be a finite number >= 0, got -0.1"),
    ({"force": float("nan")}, r"gains 'force' must be a finite number > 0, got nan"),
    ("stiff", r"unknown gains preset 'stiff'; known presets: \['firm', 'high', 'stock'\]"),
])
def test_bad_gains_are_refused_clearly(gains, message):
    with pytest.raises(ValueError, match=message):
        make_env("transfer_cube", gains=gains)


def test_gains_cli_syntax():
    assert parse_gains("high") == ServoGains(3, 3, 0.01, 3)
    assert parse_gains("arm=2, damping=0.005") == ServoGains(arm=2, damping=0.005)
    with pytest.raises(ValueError, match=r"gains 'arm': 'x' is not a number"):
        parse_gains("arm=x")
    assert ServoGains(arm=2).name == "arm=2,gripper=1,damping=0,force=1" and ServoGains(3, 3, 0.01, 3).name == "high"


def test_a_software_boost_sends_the_clipped_boosted_command_and_changes_no_servo():
    gains = parse_gains("stock,boost=1,boost_clip=0.02,boost_gripper=2")
    assert gains.boosted and not gains.is_stock and gains.servos.is_stock
    assert parse_gains(gains.name) == gains and ServoGains.resolve(gains.to_dict()) == gains
    assert "boost" not in ServoGains().to_dict() and repr(ServoGains()) == \
        "ServoGains(arm=1.0, gripper=1.0, damping=0.0, force=1.0)"
    env, stock = make_env("transfer_cube", gains=gains, seed=0), make_env("transfer_cube", seed=0)
    for name in ("actuator_gainprm", "actuator_biasprm", "actuator_forcerange"):
        assert np.array_equal(getattr(env.physics.model, name), getattr(stock.physics.model, name)), name
    td = env.reset()
    q = td["observation", "qpos"].double()
    plan = q.clone()
    plan[0] += 0.01  # within the clip: sent 0.01 + 0.01 ahead
    plan[1] -= 0.5  # beyond it: sent 0.5 + 0.02 behind
    plan[6] = q[6] - 0.25  # gripper: 0.25 + 2 x 0.25 toward closing
    env.step(td.set("action", plan.float()))
    sent_arm = env.physics.data.ctrl[[0, 1]]
    np.testing.assert_allclose(sent_arm, [float(q[0]) + 0.02, float(q[1]) - 0.52], atol=1e-6)
    from sril_trl.envs.robot import gripper_unnormalize
    np.testing.assert_allclose(env.physics.data.ctrl[6], gripper_unnormalize(float(q[6]) - 0.75), atol=1e-6)
    # the observation's last command is the plan's, not the boosted one
    assert torch.allclose(env.step(td.set("action", plan.float()))["next", "observation", "last_action"],
                          plan.float())
    # an unboosted env sends the plan itself
    stock.reset()
    stock.step(td.set("action", plan.float()))
    np.testing.assert_allclose(stock.physics.data.ctrl[[0, 1]], plan[[0, 1]].numpy(), atol=1e-6)


@pytest.mark.parametrize("control", ["joint", "joint_velocity"])
def test_specs_with_gains(control):
    env = make_env("transfer_cube", gains="high", control=control, max_steps=5)
    check_env_specs(env, seed=0)
    assert env.action_spec.shape == ((28,) if control == "joint_velocity" else (14,))


def test_velocity_feedforward_needs_damping():
    with pytest.raises(ValueError, match=r"needs gains with damping > 0"):
        make_env("transfer_cube", control="joint_velocity")


def _waist_lag(control: str, damping: float, rate: float, steps: int = 50) -> float:
    """Mean lag of the left waist behind a ramp q*(t) = q0 + rate t over the last 10 of ``steps`` steps."""
    env = make_env("transfer_cube", control=control, gains={"damping": damping}, max_steps=steps + 1)
    td = env.reset()
    start = td["observation", "qpos"].clone()
    lags = []
    for t in range(steps):
        target = start.clone()
        target[0] += rate * 0.02 * (t + 1)
        velocity = torch.zeros(14)
        velocity[0] = rate
        td["action"] = target if control == "joint" else torch.cat([target, velocity])
        td = env.step(td)["next"]
        lags.append(float(target[0] - td["observation", "qpos"][0]))
    return float(np.mean(lags[-10:]))


def test_velocity_feedforward_removes_the_damping_lag_on_a_ramp():
    # steady state on a ramp of rate r: position only kp e = kv r + friction; with feed-forward
    # kp e + kv (r - qd) = friction, qd = r: the lag shrinks by kv r / kp = damping x r exactly
    damping, rate = 0.02, 0.5
    position_only = _waist_lag("joint", damping, rate)
    feedforward = _waist_lag("joint_velocity", damping, rate)
    assert feedforward < position_only
    assert position_only - feedforward == pytest.approx(damping * rate, abs=2e-4)


def test_offload_executes_velocities_with_cor_over_positions():
    policy = make_policy("sril", chunk_size=6, d_model=16, nheads=2, enc_layers=1, dec_layers=1).eval()
    both = SRILOffload.from_policy(policy, mode="sril", action_dim=28)
    assert (both.action_dim, both.cor_dims, both.chunk_dim) == (28, 14, 28)
    # the dispersion over positions equals the position-only transform's on the same chunks
    pos = SRILOffload(6, 14, mode="sril", chunk_dim=28, action_std=[0.5] * 14)
    full = SRILOffload(6, 28, mode="sril", chunk_dim=28, cor_dims=14, action_std=[0.5] * 14)
    chunks = torch.randn(3, 6, 28, dtype=torch.float64)
    for t in (pos, full):
        buf = t._ensure_buffer(1, torch.device("cpu"), torch.float64)
        for c in chunks:
            buf = t._state.ensemble.shift(t._state.ensemble.add(buf, c[None, :, : t.action_dim]), 1)
        t._state.buf = buf
    assert torch.allclose(pos._state.ensemble.cor_next(pos._state.buf)[0],
                          full._state.ensemble.cor_next(full._state.buf)[0])
    env = TransformedEnv(make_env("transfer_cube", control="joint_velocity", gains="high", max_steps=6), both)
    check_env_specs(env, seed=0)


# ---------------------------------------------------------------------- acceleration methods
def test_stride_downsample_kept_indices_and_layout():
    data = synthetic_dataset([10, 4])
    out = StrideDownsample(3).downsample(data)
    assert out["step_orig"].tolist() == [0, 3, 6, 9, 0, 3] and out["episode"].tolist() == [0, 0, 0, 0, 1, 1]
    first = data[data["episode"] == 0]
    kept = out[out["episode"] == 0]
    # velocity targets recomputed for back-to-back execution of the kept targets at 50 Hz
    expected = (first["action"][[3, 6, 9]] - first["action"][[0, 3, 6]]) / 0.02
    assert torch.allclose(kept["action_qvel"][1:], expected)
    assert torch.equal(kept["observation", "last_action"][1:], first["action"][[0, 3, 6]])
    assert StrideDownsample(1).indices(first).tolist() == list(range(10))
    with pytest.raises(ValueError, match=r"stride must be a number >= 1, got 0"):
        StrideDownsample(0)
    with pytest.raises(ValueError, match=r"stride must be a number >= 1, got 0.5"):
        StrideDownsample(0.5)


def test_fractional_stride_alternates_the_two_integer_gaps():
    episode = synthetic_dataset([21])
    # 0, 2.5, 5, 7.5, ... rounded half up; the last step is kept as for every stride
    assert StrideDownsample(2.5).indices(episode).tolist() == [0, 3, 5, 8, 10, 13, 15, 18, 20]
    assert StrideDownsample(2.0).indices(episode).tolist() == StrideDownsample(2).indices(episode).tolist()
    assert StrideDownsample(2.0).params()["stride"] == 2 and isinstance(StrideDownsample(2.0).stride, int)
    summary = StrideDownsample(2.5).summary(synthetic_dataset([200, 301]))
    assert abs(summary["kept_ratio"] - 1 / 2.5) < 0.01
    assert make_accelerator("stride2.5").params()["stride"] == 2.5
    assert make_accelerator("idle+stride2.5").params()["stages"][1]["stride"] == 2.5
    with pytest.raises(ValueError, match=r"unknown demo acceleration 'stride0.5'"):
        make_accelerator("stride0.5")


def test_spam_is_an_episode_downsample_with_the_same_indices():
    data = synthetic_dataset([50, 70])
    spam = SPAMDownsample().fit(data)
    ep = data[data["episode"] == 1]
    stride = spam.profile(ep)["stride"].numpy()
    expected, k = [0], 0
    while k + stride[k] < len(stride):
        k += int(stride[k])
        expected.append(k)
    if expected[-1] != len(stride) - 1:
        expected.append(len(stride) - 1)
    assert spam.indices(ep).tolist() == expected
    assert spam.params()["method"] == "spam"


def _spread_sampler(spread: torch.Tensor, samples: int = 32):
    gen = torch.Generator().manual_seed(1)

    def sampler(steps):
        noise = torch.randn(samples, steps.shape[0], 14, generator=gen)
        return steps["action"] + noise * spread[steps["step"]].unsqueeze(-1)

    return sampler


def test_entropy_labels_follow_a_known_spread():
    T = 60
    data = synthetic_dataset([T])
    spread = torch.full((T,), 1.0)
    spread[10:30] = 0.01  # a precise stretch
    accel = EntropyDownsample(_spread_sampler(spread), window=1, min_segment=1, quantile=1 / 3).fit(data)
    labels = accel.labels(data)
    assert labels[10:30].all() and not labels[:10].any() and not labels[30:].any()
    h = accel.entropy(data)
    # mean log(std / sigma): the two spreads differ by log(100) per dim, up to sampling noise
    assert float(h[30:].mean() - h[10:30].mean()) == pytest.approx(np.log(100), rel=0.05)
    kept = accel.indices(data).tolist()
    assert kept == [0, 4, 8, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30, 34, 38, 42, 46, 50, 54, 58, 59]
    assert accel.params()["threshold"] == pytest.approx(float(np.quantile(h.numpy(), 1 / 3)))


def test_entropy_smoothing_and_errors():
    assert smooth_labels(np.array([0, 1, 0, 0, 0, 1, 1, 1], bool), 2).astype(int).tolist() == [0, 0, 0, 0, 0, 1, 1, 1]
    with pytest.raises(ValueError, match=r"quantile must be in \(0, 1\), got 1.5"):
        EntropyDownsample(lambda td: td, quantile=1.5)
    data = synthetic_episode(12)
    with pytest.raises(ValueError, match=r"the sampler must return \[S, B, A\] samples for B = 12 steps"):
        EntropyDownsample(lambda td: td["action"]).fit(data)
    with pytest.raises(RuntimeError, match=r"not fitted"):
        EntropyDownsample(lambda td: td["action"][None]).indices(data)


def test_act_proxy_samples_spread_with_the_latent():
    policy = make_policy("act", chunk_size=4, d_model=16, nheads=2, enc_layers=1, dec_layers=1).eval()
    td = TensorDict({"observation": {"qpos": torch.randn(2, 14), "env_state": torch.randn(2, 7)}}, [2])
    gen = torch.Generator().manual_seed(0)
    samples = policy.sample_chunks(td, 6, gen)
    assert samples.shape == (6, 2, 4, 14) and samples.std(0).mean() > 0
    # z = 0 is what the policy itself executes
    with torch.no_grad():
        zero = policy.module(*policy.inputs(td), latent=torch.zeros(2, policy.module.latent_dim))[0]
        assert torch.allclose(zero, policy(td.clone())["vla_action", "chunk"])
    with pytest.raises(ValueError, match=r"sample_chunks needs the 'act' preset"):
        make_policy("sril", chunk_size=4, d_model=16, nheads=2, enc_layers=1).sample_chunks(td, 2)


def test_make_accelerator_names():
    from sril_trl.data.accelerate import is_entropy

    assert isinstance(make_accelerator("stride2"), StrideDownsample)
    for name in ("entropy", "entropy2-6"):
        with pytest.raises(ValueError, match=r"entropy-guided acceleration needs a proxy ACT checkpoint"):
            make_accelerator(name)
    policy = make_policy("act", chunk_size=4, d_model=16, nheads=2, enc_layers=1)
    accel = make_accelerator("entropy3-6", proxy=policy, entropy={"quantile": 0.4})
    assert (accel.precise_speed, accel.casual_speed, accel.quantile) == (3, 6, 0.4)
    assert (make_accelerator("entropy", proxy=policy).precise_speed, accel.method) == (2, "entropy")
    assert [is_entropy(m) for m in ("entropy", "entropy2-6", "entropy2", "stride3", "idle+entropy")] == [
        True, True, False, False, False]
    for name in ("entropy0-4", "entropy2-"):
        with pytest.raises(ValueError, match=rf"^unknown demo acceleration '{name}'"):
            make_accelerator(name, proxy=policy)


# ---------------------------------------------------------------------- gains travel with the data
def test_gains_travel_from_the_dataset_to_the_checkpoint_and_the_report(tmp_path):
    raw = tmp_path / "raw"
    meta = record_demos("transfer_cube", 2, raw, seed=0, progress=False, gains="high")
    assert meta["gains"] == ServoGains.resolve("high").to_dict() and load_meta(raw)["gains"] == meta["gains"]
    fast = tmp_path / "fast"
    with pytest.raises(ValueError, match=r"come from 'high' servos; downsampling them for 'stock' servos needs"):
        downsample_dataset(raw, fast, StrideDownsample(2), gains="stock")
    summary = downsample_dataset(raw, fast, StrideDownsample(2), resimulate=True)
    out_meta = load_meta(fast)
    assert out_meta["gains"]["arm"] == 3.0 and out_meta["downsample"]["params"] == {"method": "stride", "fd": 50.0,
                                                                                     "stride": 2}
    assert summary["kept"] == 2 * 201 and "spam" not in out_meta  # steps 0, 2, ..., 398 and the last, 399
    run = tmp_path / "run"
    train(TrainConfig(data=str(fast), preset="sril", out=str(run), steps=2, batch_size=4, chunk_size=5,
                      d_model=16, policy={"nheads": 2, "enc_layers": 1}, val_episodes=0, progress=False))
    policy = load_policy(run, task="transfer_cube")
    assert policy.gains == ServoGains.resolve("high").to_dict()
    report = evaluate(policy, "transfer_cube", "act_te", episodes=1, max_steps=5, progress=False)
    assert report["gains"]["name"] == "high"
    report = evaluate(policy, "transfer_cube", "act_te", episodes=1, max_steps=5, progress=False, gains="stock")
    assert report["gains"]["name"] == "stock" and report["feedforward"] is False


# ---------------------------------------------------------------------- calibration
def test_choose_takes_the_fewest_calls_within_tolerance():
    sweep = [{"cot": c, "mcod": 10, "success_rate": s, "policy_calls_mean": n}
             for c, s, n in [(1.0, 0.9, 100.0), (0.9, 0.9, 60.0), (0.7, 0.88, 40.0), (0.5, 0.85, 20.0)]]
    assert choose(sweep, {"success_rate": 0.9})["cot"] == 0.7
    assert choose(sweep, {"success_rate": 0.9}, tolerance=0.0)["cot"] == 0.9
    assert choose(sweep, {"success_rate": 0.95}, tolerance=0.0) is None


def test_calibrate_writes_a_choice_that_eval_reads_back(tmp_path):
    policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1).eval()
    result = calibrate(policy, "transfer_cube", run=tmp_path, cots=[0.5], episodes=1, max_steps=20)
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert [s["cot"] for s in saved["sweep"]] == [1.0, 0.5] and saved["seeds"] == [200_000, 200_000]
    assert saved["max_steps"] == 20  # the limit its episodes ran under
    assert result["cot"] in (1.0, 0.5)
    assert load_calibration(tmp_path, "transfer_cube") == {"cot": result["cot"], "mcod": 10}
    assert load_calibration(tmp_path, "transfer_cube", gains="high") is None
    assert load_calibration(tmp_path, "bimanual_insertion") is None


# ---------------------------------------------------------------------- bench rows
def test_bench_rows_by_acceleration_and_servos(tmp_path):
    cfg = BenchConfig(name="fast", tasks=["transfer_cube"], train_seeds=[0], demos=3, episodes=1, steps=2,
                      batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      variants=["act_te", "sril"], downsample=["stride2"], gains=["stock", "high"], resimulate=True,
                      calibrate=True, calibrate_episodes=1, calibrate_cots=[0.5],
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    summary = run_bench(cfg)
    keys = [(r["variant"], r["downsample"], r["gains"]) for r in summary["rows"]]
    assert keys == [("act_te", "none", "stock"), ("act_te", "none", "high"), ("sril", "stride2", "stock"),
                    ("sril", "stride2", "high")]
    high_run = tmp_path / "cache" / "fast" / "runs" / "transfer_cube" / "sril_stride2_high_s0"
    calibration = json.loads((high_run / "calibration.json").read_text())
    assert calibration["gains"]["arm"] == 3.0 and summary["rows"][-1]["offload"]["cot"] == calibration["cot"]
    evals = tmp_path / "results" / "fast" / "evals" / "transfer_cube"
    assert json.loads((evals / "act_te_high_s0.json").read_text())["gains"]["name"] == "high"
    assert json.loads((evals / "sril_stride2_high_s0.json").read_text())["train_data"] == {
        "source": "resimulated", "servos": "high"}
    table = markdown_table(summary)
    assert "| SRIL [stride2, high] |" in table and "| ACT [stock] |" in table
    assert row_name(("sril", "stride3", "high"), [("sril", "spam", "stock")]) == "SRIL [stride3, high]"
    only_high = run_bench(BenchConfig(**{**cfg.__dict__, "sril_gains": ["high"], "calibrate": False}))
    assert [(r["variant"], r["gains"]) for r in only_high["rows"]] == [
        ("act_te", "stock"), ("act_te", "high"), ("sril", "high")]
    with pytest.raises(ValueError, match=r"sril_gains must be some of BenchConfig.gains"):
        run_bench(BenchConfig(**{**cfg.__dict__, "gains": ["stock"], "sril_gains": ["high"]}))
    with pytest.raises(ValueError, match=r"BenchConfig.policy: .*'nhead'"):
        run_bench(BenchConfig(**{**cfg.__dict__, "policy": {"nhead": 2}}))


def test_bench_calibrates_again_when_asked_for_other_calibration_settings(tmp_path):
    # a rerun with more calibration episodes (or other COTs) used to reuse the old calibration silently
    cfg = BenchConfig(name="cal", tasks=["transfer_cube"], train_seeds=[0], demos=2, episodes=1, max_steps=6,
                      steps=2, batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      variants=["sril_act"], downsample=["stride2"], calibrate=True, calibrate_episodes=1,
                      calibrate_cots=[0.5], root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    path = tmp_path / "cache" / "cal" / "runs" / "transfer_cube" / "act_stride2_stock_s0" / "calibration.json"
    run_bench(cfg)
    first = json.loads(path.read_text())
    assert (first["episodes"], [e["cot"] for e in first["sweep"]]) == (1, [1.0, 0.5])
    run_bench(cfg)  # the same settings: the same calibration, not made again
    assert json.loads(path.read_text())["wall_s"] == first["wall_s"]
    summary = run_bench(BenchConfig(**{**cfg.__dict__, "calibrate_episodes": 2, "calibrate_cots": [0.7]}))
    again = json.loads(path.read_text())
    assert (again["episodes"], again["seeds"]) == (2, [200_000, 200_001])
    assert [e["cot"] for e in again["sweep"]] == [1.0, 0.7]
    assert summary["rows"][-1]["offload"]["cot"] == again["cot"], (summary["rows"], again)


def test_bench_rows_on_recorded_demos_run_one_checkpoint_on_every_servo_setting(tmp_path):
    # no re-simulation: the accelerated demos keep their recorded (stock) observations; one checkpoint per
    # seed, calibrated and evaluated on each servo setting, its rows labelled with what it was trained on
    cfg = BenchConfig(name="rec", tasks=["transfer_cube"], train_seeds=[0], demos=3, episodes=1, steps=2,
                      batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      variants=["act_te", "sril_act"], downsample=["stride2"], gains=["stock", "high"],
                      calibrate=True, calibrate_episodes=1, calibrate_cots=[0.5],
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    summary = run_bench(cfg)
    rows = [(r["variant"], r["gains"], r["train_data"], r["train_gains"]) for r in summary["rows"]]
    assert rows == [("act_te", "stock", "raw", "stock"), ("act_te", "high", "raw", "stock"),
                    ("sril_act", "stock", "recorded", "stock"), ("sril_act", "high", "recorded", "stock")]
    assert [row_key(r) for r in summary["rows"]][2:] == [("sril_act", "stride2", "stock"),
                                                         ("sril_act", "stride2 recorded", "high")]
    runs = tmp_path / "cache" / "rec" / "runs" / "transfer_cube"
    assert sorted(p.name for p in runs.iterdir()) == ["act_s0", "act_stride2_stock_s0"]
    run = runs / "act_stride2_stock_s0"
    assert sorted(p.name for p in run.glob("calibration*.json")) == ["calibration.json", "calibration_high.json"]
    for name, gains in (("calibration.json", "stock"), ("calibration_high.json", "high")):
        assert json.loads((run / name).read_text())["gains"] == ServoGains.resolve(gains).to_dict()
    assert load_calibration(run, "transfer_cube", gains="high")["cot"] == summary["rows"][3]["offload"]["cot"]
    evals = tmp_path / "results" / "rec" / "evals" / "transfer_cube"
    assert sorted(p.name for p in evals.iterdir()) == ["act_te_high_s0.json", "act_te_s0.json",
                                                       "sril_act_stride2_stock_on-high_s0.json",
                                                       "sril_act_stride2_stock_s0.json"]
    report = json.loads((evals / "sril_act_stride2_stock_on-high_s0.json").read_text())
    assert report["gains"]["name"] == "high" and report["train_data"] == {"source": "recorded", "servos": "stock"}
    meta = json.loads((tmp_path / "cache" / "rec" / "data" / "transfer_cube_stride2_stock" / "meta.json").read_text())
    assert meta["observations"] == {"source": "recorded", "servos": "stock"}
    assert "| SRIL (ACT net) [stride2 recorded, high] |" in markdown_table(summary)
    # read back from the evaluations alone (a fresh clone has no cache), the same rows
    shutil.rmtree(tmp_path / "cache")
    again = run_bench(cfg)
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in again["rows"]] == [
        {k: v for k, v in r.items() if k != "wall_s"} for r in summary["rows"]]


def test_resimulating_demos_without_object_state_is_refused_in_one_line(tmp_path):
    data = synthetic_dataset([12, 9]).exclude(("observation", "env_state"))
    save_demos(data, tmp_path / "plain", {"task": "transfer_cube", "obs": "state"})
    with pytest.raises(ValueError, match=r"^cannot re-simulate .*plain: it has no object state "
                                         r"\(observation.env_state\), which a replay starts from"):
        downsample_dataset(tmp_path / "plain", tmp_path / "fast", make_accelerator("stride3"), resimulate=True)
    assert not (tmp_path / "fast").exists()


def test_bench_trains_an_act_network_on_the_accelerated_demos(tmp_path):
    cfg = BenchConfig(name="actnet", tasks=["transfer_cube"], train_seeds=[0], demos=2, episodes=1, steps=2,
                      batch_size=4, chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      variants=["act_te", "sril_act_no_sil", "sril_act"], downsample=["stride2", "spam"],
                      calibrate=True, calibrate_episodes=1, calibrate_cots=[0.5],
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    summary = run_bench(cfg)
    assert [row_key(r) for r in summary["rows"]] == [
        ("act_te", "none", "stock"), ("sril_act_no_sil", "stride2", "stock"), ("sril_act", "stride2", "stock"),
        ("sril_act_no_sil", "spam", "stock"), ("sril_act", "spam", "stock")]
    runs = tmp_path / "cache" / "actnet" / "runs" / "transfer_cube"
    assert sorted(p.name for p in runs.iterdir()) == ["act_s0", "act_spam_s0", "act_stride2_stock_s0"]
    data = tmp_path / "cache" / "actnet" / "data"
    for run, dataset in [("act_s0", "transfer_cube"), ("act_stride2_stock_s0", "transfer_cube_stride2_stock"),
                         ("act_spam_s0", "transfer_cube_spam")]:
        config = json.loads((runs / run / "config.json").read_text())
        assert (config["preset"], Path(config["data"]).name) == ("act", dataset)
    calibration = json.loads((runs / "act_stride2_stock_s0" / "calibration.json").read_text())
    assert summary["rows"][2]["offload"]["cot"] == calibration["cot"] == 0.5
    assert summary["rows"][1]["offload"]["mode"] == "act_te" and summary["rows"][2]["offload"]["mode"] == "sril"
    table = markdown_table(summary)
    assert "| SRIL (ACT net) [stride2] |" in table and "| SRIL (ACT net, W/O SIL) [spam] |" in table
