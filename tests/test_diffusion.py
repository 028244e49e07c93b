"""The diffusion preset (sril_trl.modules.diffusion): scheduler, denoiser, sampler, masked loss, training,
checkpoints, and execution under SRILOffload -- against hand-computed references."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from sril_trl import keys
from sril_trl.errors import UserError
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.modules import (
    DiffusionPolicy,
    MaskedDiffusionLoss,
    NoiseScheduler,
    identity_stats,
    load_policy,
    make_loss,
    make_policy,
    policy_checkpoint,
    save_checkpoint,
    total_loss,
)

K = 5
T = 100
TINY = dict(chunk_size=K, d_model=32, nheads=4, enc_layers=1, dec_layers=2, image_size=(24, 32))


def tiny(obs="state", stats=None, **kw):
    torch.manual_seed(0)
    return make_policy("diffusion", obs=obs, stats=stats, **{**TINY, **kw})


def cosine_abar(t: int) -> float:
    """Squared-cosine abar_t (Nichol & Dhariwal): the capped betas telescope to f((t+1)/T) / f(0) for t < T-1."""
    def f(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    return f((t + 1) / T) / f(0.0)


# ---------------------------------------------------------------------------------------------- scheduler
def test_schedules_and_timesteps_match_hand_computed():
    cos = NoiseScheduler(T, "squaredcos_cap_v2")
    for t in (0, 1, 50, 90, 98):
        assert cos.alphas_cumprod[t].item() == pytest.approx(cosine_abar(t), rel=1e-5)
    assert cos.alphas_cumprod[99].item() < 1e-6  # the last beta is capped at 0.999
    lin = NoiseScheduler(T, "linear")
    betas = torch.linspace(1e-4, 0.02, T, dtype=torch.float64)
    assert lin.alphas_cumprod[30].item() == pytest.approx(torch.prod(1 - betas[:31]).item(), rel=1e-6)
    assert [t for t, _ in cos.timesteps(10)] == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert cos.timesteps(10)[0] == (90, 80) and cos.timesteps(10)[-1] == (0, -10)
    assert cos.timesteps(100)[0] == (99, 98) and len(cos.timesteps(100)) == 100
    x0, noise, t = torch.randn(3, K, 14), torch.randn(3, K, 14), torch.tensor([0, 50, 90])
    ab = torch.tensor([cosine_abar(0), cosine_abar(50), cosine_abar(90)])[:, None, None]
    torch.testing.assert_close(cos.add_noise(x0, noise, t), ab.sqrt() * x0 + (1 - ab).sqrt() * noise)
    assert "alphas_cumprod" not in cos.state_dict()  # derived from the config


@pytest.mark.parametrize("sampler,steps", [("ddim", 10), ("ddim", 3), ("ddpm", 100), ("ddpm", 10)])
def test_reverse_chain_with_the_true_noise_recovers_x0(sampler, steps):
    """With an oracle noise prediction, DDIM and DDPM end exactly at the clean sample."""
    sched = NoiseScheduler(T)
    x0 = 2.0 * torch.randn(4, K, 14, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, K, 14, generator=g, dtype=torch.float64)
    for t, t_prev in sched.timesteps(steps):
        ab = sched.alphas_cumprod.double()[t]
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        x = sched.step(eps, t, t_prev, x, sampler=sampler, clip_sample=None, generator=g)
    torch.testing.assert_close(x, x0, rtol=1e-6, atol=1e-6)  # (the oracle uses the float32 abar)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_reverse_chain_with_the_exact_gaussian_denoiser_samples_the_data_distribution(sampler):
    """Data x0 ~ N(mu, s^2): E[eps | x_t] = sqrt(1-a) (x_t - sqrt(a) mu) / (a s^2 + 1 - a) in closed form.

    Both full 100-step chains then draw from N(mu, s^2) (20k samples: the mean's standard error is
    0.002, the std's 0.0015); the samplers differ only with an imperfect denoiser.
    """
    mu, s = 0.7, 0.3
    sched = NoiseScheduler(T)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20_000, 1, 1, generator=g, dtype=torch.float64)
    for t, t_prev in sched.timesteps(T):
        a = sched._alphas_cumprod[t]
        eps = (1 - a) ** 0.5 * (x - a**0.5 * mu) / (a * s * s + 1 - a)
        x = sched.step(eps, t, t_prev, x, sampler=sampler, clip_sample=6.0, generator=g)
    assert x.mean().item() == pytest.approx(mu, abs=0.01)
    assert x.std().item() == pytest.approx(s, abs=0.02)


# ---------------------------------------------------------------------------------------------- policy
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_keys_shapes_and_attributes(obs, data, stats):
    policy = tiny(obs, stats).eval()
    assert isinstance(policy, DiffusionPolicy)
    expected_in = [keys.QPOS, keys.QVEL, keys.EEFT, keys.LAST_ACTION]
    expected_in += [keys.ENV_STATE] if obs == "state" else [keys.image_key("top")]
    assert policy.in_keys == expected_in and policy.out_keys == [keys.ACTION_CHUNK_KEY]
    assert (policy.chunk_size, policy.action_dim, policy.chunk_dim, policy.preset) == (K, 14, 14, "diffusion")
    torch.testing.assert_close(policy.action_std, stats["action", "std"])
    cfg = policy.config
    assert (cfg["diffusion_steps"], cfg["inference_steps"], cfg["sampler"], cfg["beta_schedule"],
            cfg["clip_sample"], cfg["dec_layers"]) == (100, 10, "ddpm", "squaredcos_cap_v2", 6.0, 2)
    assert make_policy("diffusion", d_model=16, nheads=2).config["dec_layers"] == 4  # the preset's default
    assert make_policy("diffusion", d_model=16, nheads=2, sampler="ddim").inference_steps == 10
    with torch.no_grad():
        for batch in [(3,), (), (2, 2)]:
            td = data[:4].reshape(2, 2) if batch == (2, 2) else (data[0] if batch == () else data[:3])
            assert policy(td.clone())[keys.ACTION_CHUNK_KEY].shape == (*batch, K, 14)


def test_denoiser_output_shapes_and_checks(data, stats):
    policy = tiny("state", stats)
    net = policy.module
    memory, _, _ = net.encode(*policy.inputs(data[:3]))
    assert memory.shape == (3, 3, 32)  # state MLP, last_action and env_state tokens
    eps = net.denoise(torch.randn(3, K, 14), torch.tensor([0, 50, 99]), memory)
    assert eps.shape == (3, K, 14)
    with pytest.raises(ValueError, match=r"x \[N, K, C\] = \[3, 5, 14\]"):
        net.denoise(torch.randn(3, K, 28), torch.tensor([0, 1, 2]), memory)


def test_sample_is_the_ddim_chain_in_physical_units(data, stats):
    """The policy output equals a hand-written DDIM chain (closed-form abar) from the seeded noise."""
    policy = tiny("state", stats, sampler="ddim").eval()
    td = data[:2].clone()
    with torch.no_grad():
        chunk = policy.set_seed(7)(td.clone())[keys.ACTION_CHUNK_KEY]
        net = policy.module
        memory = net.encode(*policy.inputs(td))[0]
        x = torch.randn(2, K, 14, generator=torch.Generator().manual_seed(7))
        for t in range(90, -1, -10):
            ab, ab_prev = cosine_abar(t), (cosine_abar(t - 10) if t >= 10 else 1.0)
            eps = net.denoise(x, torch.full((2,), t), memory)
            x0 = ((x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-6.0, 6.0)
            eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
            x = math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps
    expected = x * stats["action", "std"] + stats["action", "mean"]
    torch.testing.assert_close(chunk, expected, rtol=1e-4, atol=1e-5)


def test_default_sample_is_the_strided_ddpm_chain_in_physical_units(data, stats):
    """Default sampler: DDPM posterior steps between timesteps 10 apart, noise drawn in chain order."""
    policy = tiny("state", stats).eval()
    assert (policy.sampler, policy.inference_steps) == ("ddpm", 10)
    td = data[:2].clone()
    with torch.no_grad():
        chunk = policy.set_seed(7)(td.clone())[keys.ACTION_CHUNK_KEY]
        net = policy.module
        memory = net.encode(*policy.inputs(td))[0]
        g = torch.Generator().manual_seed(7)
        x = torch.randn(2, K, 14, generator=g)
        for t in range(90, -1, -10):
            ab, ab_prev = cosine_abar(t), (cosine_abar(t - 10) if t >= 10 else 1.0)
            beta = 1 - ab / ab_prev
            eps = net.denoise(x, torch.full((2,), t), memory)
            x0 = ((x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-6.0, 6.0)
            x = (math.sqrt(ab_prev) * beta * x0 + math.sqrt(1 - beta) * (1 - ab_prev) * x) / (1 - ab)
            if t > 0:
                x = x + math.sqrt(beta * (1 - ab_prev) / (1 - ab)) * torch.randn(2, K, 14, generator=g)
    expected = x * stats["action", "std"] + stats["action", "mean"]
    torch.testing.assert_close(chunk, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampling_is_deterministic_under_a_fixed_seed(sampler, data, stats):
    policy = tiny("state", stats, sampler=sampler, inference_steps=10).eval()
    td = data[:3]

    def sample():
        with torch.no_grad():
            return policy(td.clone())[keys.ACTION_CHUNK_KEY]

    policy.set_seed(0)
    a = sample()
    policy.set_seed(0)
    b = sample()
    policy.set_seed(1)
    c = sample()
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-3
    assert (sample() - b).abs().max() > 1e-3  # the generator advances: the next call samples anew
    policy.set_seed(None)  # the global RNG
    torch.manual_seed(5)
    d = sample()
    torch.manual_seed(5)
    torch.testing.assert_close(sample(), d, rtol=0, atol=0)


def test_set_sampler_changes_the_chain_and_the_config(stats):
    policy = tiny("state", stats)
    assert policy.set_sampler("ddpm", 100) is policy
    assert (policy.sampler, policy.inference_steps, policy.config["inference_steps"]) == ("ddpm", 100, 100)
    policy.set_sampler(inference_steps=20)
    assert (policy.sampler, policy.inference_steps) == ("ddpm", 20)
    policy.set_sampler("ddim")  # keeps the step count
    assert (policy.sampler, policy.inference_steps, policy.config["sampler"]) == ("ddim", 20, "ddim")
    with pytest.raises(ValueError, match=r"inference_steps must be an int in \[1, diffusion_steps=100\]"):
        policy.set_sampler(inference_steps=101)


def test_bad_settings_raise_clear_errors(stats):
    with pytest.raises(ValueError, match="sampler must be one of"):
        make_policy("diffusion", d_model=16, nheads=2, sampler="euler")
    with pytest.raises(ValueError, match="beta_schedule must be one of"):
        make_policy("diffusion", d_model=16, nheads=2, beta_schedule="cosine")
    with pytest.raises(ValueError, match="diffusion_steps must be an int >= 2"):
        make_policy("diffusion", d_model=16, nheads=2, diffusion_steps=1)
    with pytest.raises(ValueError, match="clip_sample must be a float > 0 or None"):
        make_policy("diffusion", d_model=16, nheads=2, clip_sample=0)
    with pytest.raises(ValueError, match="d_model must be even"):
        make_policy("diffusion", d_model=15, nheads=3)
    with pytest.raises(TypeError, match="needs a diffusion policy"):
        MaskedDiffusionLoss(make_policy("act", d_model=16, nheads=2, chunk_size=K))
    loss = make_loss(tiny("state", stats))
    batch = TensorDict({"observation": synthetic_dataset([6])[:2]["observation"]}, [2])
    with pytest.raises(KeyError, match="no target chunk"):
        loss(batch)
    with pytest.raises(ValueError, match=r"must be \[\*B, K, C\] with K, C = 5, 14"):
        loss(batch.set(keys.ACTION_CHUNK_KEY, torch.zeros(2, K, 28)))


# ---------------------------------------------------------------------------------------------- loss
def hand_batch(n_pad=(2, 0)):
    """Two samples, K = 5, the first with its last ``n_pad[0]`` chunk steps padded."""
    g = torch.Generator().manual_seed(11)
    obs = {name: torch.randn(2, dim, generator=g) for name, dim in
           [("qpos", 14), ("qvel", 14), ("eeft", 2), ("env_state", 7), ("last_action", 14)]}
    pad = torch.zeros(2, K, dtype=torch.bool)
    for i, p in enumerate(n_pad):
        if p:
            pad[i, K - p:] = True
    return TensorDict({"observation": obs, "vla_action": {"chunk": torch.randn(2, K, 14, generator=g)},
                       "action_is_pad": pad}, [2])


def test_masked_loss_is_the_eps_mse_over_valid_steps(stats):
    policy = tiny("state", stats).eval()
    loss = make_loss(policy)
    assert isinstance(loss, MaskedDiffusionLoss)
    assert loss.in_keys == [*policy.in_keys, keys.ACTION_CHUNK_KEY, keys.ACTION_IS_PAD_KEY]
    batch = hand_batch()
    out = loss(batch)
    assert list(out.keys()) == ["loss_diffusion_bc"] and total_loss(out) is out["loss_diffusion_bc"]
    # the eval-mode draws: t then noise from a generator seeded with eval_seed = 0
    g = torch.Generator().manual_seed(0)
    t = torch.randint(T, (2,), generator=g)
    noise = torch.randn(2, K, 14, generator=g)
    assert t.max() < T - 1  # (abar_99 is capped: not the closed form)
    ab = torch.tensor([cosine_abar(int(i)) for i in t])[:, None, None]
    x0 = (batch[keys.ACTION_CHUNK_KEY] - stats["action", "mean"]) / stats["action", "std"]
    net = policy.module
    with torch.no_grad():
        eps = net.denoise(ab.sqrt() * x0 + (1 - ab).sqrt() * noise, t, net.encode(*policy.inputs(batch))[0])
    err = (eps - noise) ** 2
    expected = (err[0, :3].sum() + err[1].sum()) / ((3 + 5) * 14)
    torch.testing.assert_close(out["loss_diffusion_bc"], expected, rtol=1e-5, atol=1e-6)
    # the eval noise stream advances over batches and restarts on request
    assert loss(batch)["loss_diffusion_bc"] != out["loss_diffusion_bc"]
    loss.reset_eval_noise()
    torch.testing.assert_close(loss(batch)["loss_diffusion_bc"], out["loss_diffusion_bc"], rtol=0, atol=0)


def test_masked_loss_ignores_padded_steps(stats, monkeypatch):
    """An oracle denoiser, off by 100 on the padded steps only, has zero loss; 1 off at one valid entry
    gives 1 / (valid steps x 14)."""
    policy = tiny("state", stats).eval()
    net = policy.module
    loss = make_loss(policy)
    batch = hand_batch(n_pad=(2, 1))
    x0 = (batch[keys.ACTION_CHUNK_KEY] - stats["action", "mean"]) / stats["action", "std"]
    pad = batch[keys.ACTION_IS_PAD_KEY]
    offset = torch.zeros(2, K, 14)

    def oracle(x, t, memory):
        ab = net.scheduler.alphas_cumprod[t][:, None, None]
        return (x - ab.sqrt() * x0) / (1 - ab).sqrt() + 100.0 * pad[..., None] + offset

    monkeypatch.setattr(net, "denoise", oracle)
    assert loss(batch)["loss_diffusion_bc"].item() == pytest.approx(0.0, abs=1e-6)
    offset[1, 0, 3] = 1.0
    assert loss(batch)["loss_diffusion_bc"].item() == pytest.approx(1 / ((3 + 4) * 14), rel=1e-4)
    offset.zero_()
    no_mask = batch.exclude(keys.ACTION_IS_PAD_KEY)  # without the mask every step counts
    assert loss(no_mask)["loss_diffusion_bc"].item() == pytest.approx(100.0**2 * 3 / (2 * K), rel=1e-4)


def test_training_mode_loss_uses_the_global_rng_and_trains_the_encoder(stats):
    policy = tiny("state", stats, dropout=0.0).train()
    loss = make_loss(policy)
    batch = hand_batch()
    torch.manual_seed(3)
    a = loss(batch)["loss_diffusion_bc"]
    torch.manual_seed(3)
    b = loss(batch)["loss_diffusion_bc"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    a.backward()
    assert policy.module.state_proj[0].weight.grad.abs().sum() > 0  # end to end: the encoder learns
    assert policy.module.time_mlp[0].weight.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------- training
def test_few_steps_lower_the_training_loss(tmp_path):
    from sril_trl.train import TrainConfig, train

    data = synthetic_dataset([30, 30, 30], seed=2)
    cfg = TrainConfig(data=data, out=str(tmp_path), preset="diffusion", steps=100, batch_size=16, chunk_size=K,
                      d_model=32, lr=1e-3, policy={"nheads": 4, "enc_layers": 1, "dec_layers": 1, "dropout": 0.0},
                      log_every=10, eval_every=50, ckpt_every=100, progress=False)
    train(cfg)
    log = json.loads((tmp_path / "log.json").read_text())
    losses = [e["loss"] for e in log["train"]]
    # eps-prediction MSE: ~1 (the noise variance) for an untrained denoiser
    assert len(losses) == 10 and losses[0] > 0.9 and losses[-1] < 0.6 * losses[0]
    val = [e["loss"] for e in log["val"]]
    assert [e["step"] for e in log["val"]] == [0, 50, 100] and val[-1] < val[0]
    policy = load_policy(tmp_path)
    assert isinstance(policy, DiffusionPolicy) and not policy.training


def test_resume_gives_the_uninterrupted_weights_and_validation(tmp_path):
    """Training noise comes from the saved global RNG, validation noise from the loss's own seeded stream."""
    from sril_trl.train import TrainConfig, train

    data = synthetic_dataset([12, 15, 10], seed=1)
    base = dict(data=data, preset="diffusion", steps=6, batch_size=8, chunk_size=4, d_model=16, lr=1e-3,
                policy={"nheads": 2, "enc_layers": 1, "dec_layers": 1}, eval_every=3, ckpt_every=2,
                log_every=2, progress=False)
    train(TrainConfig(**base, out=str(tmp_path / "full")))
    train(TrainConfig(**{**base, "steps": 3}, out=str(tmp_path / "part")))
    train(TrainConfig(**base, out=str(tmp_path / "part"), resume=True))
    a, b = load_policy(tmp_path / "full").state_dict(), load_policy(tmp_path / "part").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    logs = [json.loads((tmp_path / run / "log.json").read_text())["val"] for run in ("full", "part")]
    assert [e["step"] for e in logs[0]] == [0, 3, 6] and logs[0] == logs[1]


def test_cli_trains_the_preset_and_the_checkpoint_loads(tmp_path):
    from sril_trl.cli import main
    from sril_trl.data import save_demos

    demos = tmp_path / "demos"
    save_demos(synthetic_dataset([9, 9]), demos, {"task": "transfer_cube", "obs": "state"})
    run = tmp_path / "run"
    argv = ["train", "--data", str(demos), "--preset", "diffusion", "--steps", "2", "--batch-size", "2",
            "--chunk-size", "3", "--d-model", "16", "--nheads", "2", "--enc-layers", "1", "--dec-layers", "1",
            "--out", str(run), "--eval-every", "2", "--no-progress"]
    assert main(argv) == 0
    policy = load_policy(run, task="transfer_cube")
    assert isinstance(policy, DiffusionPolicy) and policy.config["preset"] == "diffusion"
    assert (policy.chunk_size, policy.sampler, policy.inference_steps) == (3, "ddpm", 10)
    # the sampler is an inference setting: a resumed run may change it, eval may override it
    assert main(argv[:-1] + ["--steps", "3", "--resume", "--sampler", "ddim", "--inference-steps", "4",
                             "--no-progress"]) == 0
    assert (load_policy(run).sampler, load_policy(run).inference_steps) == ("ddim", 4)
    report = tmp_path / "eval.json"
    assert main(["eval", "--run", str(run), "--task", "transfer_cube", "--variant", "act_chunk", "--episodes", "1",
                 "--max-steps", "4", "--sampler", "ddpm", "--inference-steps", "2", "--out", str(report)]) == 0
    assert json.loads(report.read_text())["policy"] == {"preset": "diffusion", "obs": "state", "chunk_size": 3,
                                                        "sampler": "ddpm", "inference_steps": 2}
    act = tmp_path / "act"
    assert main(["train", "--data", str(demos), "--preset", "act", "--steps", "1", "--batch-size", "2", "--chunk-size",
                 "3", "--d-model", "16", "--nheads", "2", "--enc-layers", "1", "--out", str(act), "--no-progress"]) == 0
    assert main(["eval", "--run", str(act), "--task", "transfer_cube", "--episodes", "1", "--max-steps", "2",
                 "--sampler", "ddim"]) == 2  # one line on stderr: sril eval: --sampler/... apply to diffusion policies
    with pytest.raises(UserError, match="apply to diffusion policies"):
        main(["--debug", "eval", "--run", str(act), "--task", "transfer_cube", "--episodes", "1", "--max-steps", "2",
              "--sampler", "ddim"])


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_checkpoint_round_trip_same_chunks_under_a_seed(obs, data, stats, tmp_path):
    policy = tiny(obs, stats, task="transfer_cube").eval().set_sampler("ddpm", 5)
    save_checkpoint(policy_checkpoint(policy), tmp_path / "checkpoint.pt")
    loaded = load_policy(tmp_path, task="transfer_cube")
    assert isinstance(loaded, DiffusionPolicy) and loaded.config == policy.config
    assert (loaded.sampler, loaded.inference_steps) == ("ddpm", 5)
    with torch.no_grad():
        a = policy.set_seed(3)(data[:3].clone())[keys.ACTION_CHUNK_KEY]
        b = loaded.set_seed(3)(data[:3].clone())[keys.ACTION_CHUNK_KEY]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- execution
@pytest.fixture(scope="module")
def near_start_stats():
    """Stats whose action mean is the reset pose and std 0.01: sampled chunks stay within 0.06 of it."""
    envs = pytest.importorskip("sril_trl.envs")
    start = envs.make_env("transfer_cube", obs="state", seed=0).reset()[keys.QPOS]
    stats = identity_stats({k: d for k, d in [(keys.QPOS, 14), (keys.QVEL, 14), (keys.EEFT, 2),
                                              (keys.ENV_STATE, 7), (keys.LAST_ACTION, 14), (keys.ACTION_KEY, 14)]})
    stats["action", "mean"] = start
    stats["action", "std"] = torch.full((14,), 0.01)
    return stats


@pytest.mark.parametrize("mode,steps", [("act_chunk", [4, 4, 4]), ("act_te", [1, 1, 1, 1]),
                                        ("sril", [1, 3, 1, 3])])
def test_runs_under_sril_offload(mode, steps, near_start_stats):
    from sril_trl.envs import make_env
    from sril_trl.transforms.offload import SRILOffload

    policy = make_policy("diffusion", chunk_size=4, d_model=16, nheads=2, enc_layers=1, dec_layers=1,
                         stats=near_start_stats).eval()
    # sril: a tiny cot offloads whenever mced = 2 predictions cover the next step: 1, 1 + mcod, 1, ...
    kwargs = dict(cot=1e-6, mced=2, mcod=2) if mode == "sril" else {}
    env = TransformedEnv(make_env("transfer_cube", obs="state", seed=0, max_steps=40),
                         SRILOffload.from_policy(policy, mode=mode, **kwargs))
    policy.set_seed(0)
    with torch.no_grad():
        rollout = env.rollout(len(steps), policy)
    assert rollout["next", "sril", "steps"].reshape(-1).tolist() == steps
    assert not rollout["next", "fault"].any()
    # the first executed action is the first step of the first sampled chunk (one prediction: no ensemble)
    with torch.no_grad():
        first = policy.set_seed(0)(rollout[0].exclude(keys.ACTION_CHUNK_KEY))[keys.ACTION_CHUNK_KEY]
    torch.testing.assert_close(first, rollout[0][keys.ACTION_CHUNK_KEY], rtol=0, atol=0)
    after = rollout[0]["next", "observation", "last_action"] if mode != "act_chunk" else None
    if after is not None:
        torch.testing.assert_close(after, first[0], rtol=0, atol=1e-6)
    else:  # open loop: the K-th executed action is the chunk's last step
        torch.testing.assert_close(rollout[0]["next", "observation", "last_action"], first[-1], rtol=0, atol=1e-6)
    assert (rollout[keys.ACTION_CHUNK_KEY] - near_start_stats["action", "mean"]).abs().max() <= 0.06 + 1e-6
    env.close()
