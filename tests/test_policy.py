"""Chunk policies (sril_trl.modules): shapes/keys, normalization, masked losses, backbone, checkpoints."""
from __future__ import annotations

import pytest
import torch

from sril_trl import keys
from sril_trl.modules import (
    PAPER_CONFIG,
    FrozenBatchNorm2d,
    ResNetBackbone,
    compute_stats,
    load_policy,
    make_loss,
    make_policy,
    policy_checkpoint,
    save_checkpoint,
    sine_position_embedding_2d,
    total_loss,
)

K = 5
TINY = dict(chunk_size=K, d_model=32, nheads=4, enc_layers=1, dec_layers=1, image_size=(24, 32))
STATE_KEYS = {
    "sril": [keys.QPOS, keys.QVEL, keys.EEFT, keys.LAST_ACTION],
    "act": [keys.QPOS],
}


def tiny(preset, obs="state", stats=None, **kw):
    torch.manual_seed(0)
    return make_policy(preset, obs=obs, stats=stats, **{**TINY, **kw})


def with_targets(td, policy, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = td.clone()
    td.set(keys.ACTION_CHUNK_KEY, torch.randn(*td.shape, K, policy.chunk_dim, generator=g))
    pad = torch.zeros(*td.shape, K, dtype=torch.bool)
    pad[..., 3:] = True
    td.set(keys.ACTION_IS_PAD_KEY, pad)
    return td


@pytest.mark.parametrize("preset", ["sril", "act"])
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_keys_shapes_and_attributes(preset, obs, data, stats):
    policy = tiny(preset, obs, stats).eval()
    expected_in = STATE_KEYS[preset] + ([keys.ENV_STATE] if obs == "state" else [keys.image_key("top")])
    assert policy.in_keys == expected_in
    assert policy.out_keys == [keys.ACTION_CHUNK_KEY]
    c = 28 if preset == "sril" else 14
    assert (policy.chunk_size, policy.action_dim, policy.chunk_dim, policy.preset) == (K, 14, c, preset)
    torch.testing.assert_close(policy.action_std, stats["action", "std"])
    assert policy.config["obs"] == obs and policy.task is None
    with torch.no_grad():
        for batch in [(3,), (), (2, 2)]:
            td = data[:4].reshape(2, 2) if batch == (2, 2) else (data[0] if batch == () else data[:3])
            out = policy(td.clone())
            assert out[keys.ACTION_CHUNK_KEY].shape == (*batch, K, c)
            assert "mu" not in out.keys()


@pytest.mark.parametrize("preset", ["sril", "act"])
def test_chunk_is_in_physical_units(preset, data, stats):
    """A zero head outputs the normalized chunk 0, i.e. the training mean of each target dim."""
    policy = tiny(preset, "state", stats).eval()
    torch.nn.init.zeros_(policy.module.head.weight)
    torch.nn.init.zeros_(policy.module.head.bias)
    mean = stats["action", "mean"]
    if preset == "sril":
        mean = torch.cat([mean, stats["action_qvel", "mean"]])
    chunk = policy(data[:2].clone())[keys.ACTION_CHUNK_KEY]
    torch.testing.assert_close(chunk, mean.expand(2, K, -1))


def test_compute_stats_and_round_trip(data):
    stats = compute_stats(data)
    action = data["action"]
    torch.testing.assert_close(stats["action", "mean"], action.mean(0))
    torch.testing.assert_close(stats["action", "std"], ((action - action.mean(0)) ** 2).mean(0).sqrt())
    # env_state dims 0, 1, 3.. are constant zeros in the synthetic data: floored std
    assert stats["observation", "env_state", "std"][0] == 1e-2
    assert stats["observation", "env_state", "std"][2] > 1e-2
    assert set(stats["observation"].keys()) == {"qpos", "qvel", "eeft", "env_state", "last_action"}
    assert "image" not in stats["observation"].keys()
    policy = tiny("sril", "state", stats)
    norm = policy.module.norm["qpos"]
    x = data["observation", "qpos"]
    torch.testing.assert_close(norm(x), (x - x.mean(0)) / stats["observation", "qpos", "std"])
    torch.testing.assert_close(norm.inverse(norm(x)), x)


def test_sril_loss_is_masked_mse_over_valid_steps(data, stats):
    policy = tiny("sril", "state", stats, dropout=0.0)
    loss = make_loss(policy)
    td = with_targets(data[:4], policy)
    with torch.no_grad():
        pred = policy(td.clone())[keys.ACTION_CHUNK_KEY]
    std = torch.cat([stats["action", "std"], stats["action_qvel", "std"]])
    err = ((pred - td[keys.ACTION_CHUNK_KEY]) / std) ** 2  # [4, K, 28]
    expected = err[:, :3].sum() / (4 * 3 * 28)
    value = total_loss(loss(td))
    torch.testing.assert_close(value, expected)
    changed = td.clone()
    changed[keys.ACTION_CHUNK_KEY][:, 3:] += 100.0  # padded steps
    torch.testing.assert_close(total_loss(loss(changed)), value)
    changed[keys.ACTION_CHUNK_KEY][:, 0] += 1.0  # a valid step
    assert total_loss(loss(changed)) > value + 0.1


def test_act_loss_masked_l1_plus_kl(data, stats):
    policy = tiny("act", "state", stats, dropout=0.0)
    loss = make_loss(policy)
    td = with_targets(data[:4], policy)
    std = stats["action", "std"]
    # eval mode: z = 0, KL = 0, the loss is the masked std-scaled L1
    policy.eval()
    with torch.no_grad():
        pred = policy(td.clone())[keys.ACTION_CHUNK_KEY]
        out = loss(td)
    expected = ((pred - td[keys.ACTION_CHUNK_KEY]).abs() / std)[:, :3].mean()
    torch.testing.assert_close(out["loss_act"], expected)
    assert out["loss_kl"] == 0
    # training mode: the CVAE posterior; padded targets change neither z nor the loss
    policy.train()
    torch.manual_seed(1)
    out = loss(td)
    torch.manual_seed(1)
    fwd = policy(td.clone())
    mu, log_var = fwd["mu"], fwd["log_var"]
    kl = (-0.5 * (1 + log_var - mu**2 - log_var.exp())).sum(-1).mean()
    recon = ((fwd[keys.ACTION_CHUNK_KEY] - td[keys.ACTION_CHUNK_KEY]).abs() / std)[:, :3].mean()
    torch.testing.assert_close(out["loss_kl"], kl.detach())
    torch.testing.assert_close(out["loss_act"], recon + 10.0 * kl)
    changed = td.clone()
    changed[keys.ACTION_CHUNK_KEY][:, 3:] = 1e3
    torch.manual_seed(1)
    torch.testing.assert_close(loss(changed)["loss_act"], out["loss_act"])
    out["loss_act"].backward()
    assert policy.module.cvae_action_proj.weight.grad.abs().sum() > 0


def test_missing_observation_key_errors(data, stats):
    policy = tiny("sril", "state", stats)
    with pytest.raises(KeyError, match="qvel"):
        policy(data[:2].exclude(keys.QVEL))
    pixel = tiny("act", "pixels", stats).eval()
    with pytest.raises(KeyError, match=r"'image', 'top'.*obs='state'"):
        pixel(data[:2].exclude(keys.IMAGE_KEY))
    with pytest.raises(ValueError, match=r"qpos.*14"):
        policy(data[:2].set(keys.QPOS, torch.zeros(2, 13)))
    with pytest.raises(ValueError, match="preset"):
        make_policy("nope")
    with pytest.raises(ValueError, match="nheads"):
        make_policy("sril", d_model=30, nheads=4)


def test_images_are_resized_to_image_size(data, stats):
    """A uniform image of any size resizes to the same uniform image at image_size (24x32)."""
    policy = tiny("sril", "pixels", stats).eval()
    colour = torch.tensor([10, 128, 250], dtype=torch.uint8)[:, None, None]
    outs = []
    with torch.no_grad():
        for h, w in [(24, 32), (48, 64), (30, 50)]:
            td = data[:2].clone()
            td.set(keys.image_key("top"), colour.expand(2, 3, h, w).clone())
            outs.append(policy(td)[keys.ACTION_CHUNK_KEY])
    torch.testing.assert_close(outs[1], outs[0])
    torch.testing.assert_close(outs[2], outs[0])
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\]"):
        policy(data[:2].set(keys.image_key("top"), torch.zeros(2, 4, 24, 32, dtype=torch.uint8)))


def test_backbone_layout_matches_torchvision(tmp_path):
    net18 = ResNetBackbone("resnet18", norm="batch")
    names = set(net18.state_dict())
    assert len(names) == 120  # torchvision resnet18's 122 entries minus fc.weight, fc.bias
    assert {"conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
            "layer2.0.downsample.1.num_batches_tracked", "layer4.1.bn2.bias"} <= names
    assert len(ResNetBackbone("resnet34", norm="batch").state_dict()) == 216  # 218 minus fc
    # a torchvision-style file (with fc, BN stats) loads into the frozen-BN backbone: same function
    torch.manual_seed(0)
    for m in net18.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
    state = {**net18.state_dict(), "fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}
    torch.save(state, tmp_path / "resnet18.pth")
    frozen = ResNetBackbone("resnet18", norm="frozen", pretrained=tmp_path / "resnet18.pth")
    assert isinstance(frozen.bn1, FrozenBatchNorm2d)
    x = torch.randn(2, 3, 32, 32)
    torch.testing.assert_close(frozen(x), net18.eval()(x), atol=1e-4, rtol=1e-4)
    policy = make_policy("act", obs="pixels", pretrained_backbone=tmp_path / "resnet18.pth", **TINY)
    assert policy.config["backbone_norm"] == "frozen"
    torch.testing.assert_close(policy.module.backbone.conv1.weight, net18.conv1.weight)
    torch.save({"conv1.weight": torch.zeros(1)}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a torchvision resnet18"):
        ResNetBackbone("resnet18", pretrained=tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        ResNetBackbone("resnet18", pretrained=tmp_path / "absent.pt")


def test_sine_position_embedding_values():
    pos = sine_position_embedding_2d(2, 3, 8)
    two_pi = 2 * torch.pi
    # channel 0: sin(row/(H) * 2pi / 1); channel 4 (first column channel): sin(col/W * 2pi)
    torch.testing.assert_close(pos[0, :, 0], torch.sin(torch.tensor([1 / 2, 2 / 2]) * two_pi), atol=1e-5, rtol=0)
    torch.testing.assert_close(pos[4, 0, :], torch.sin(torch.tensor([1 / 3, 2 / 3, 1.0]) * two_pi), atol=1e-5, rtol=0)
    # channel 3: cos(row_embed / 10000^(2*1/4))
    torch.testing.assert_close(pos[3, 1, 0], torch.cos(torch.tensor(two_pi / 100.0)), atol=1e-5, rtol=0)


@pytest.mark.parametrize("preset,obs", [("sril", "pixels"), ("act", "state")])
def test_checkpoint_round_trip(preset, obs, data, stats, tmp_path):
    policy = tiny(preset, obs, stats, task="transfer_cube").eval()
    path = save_checkpoint(policy_checkpoint(policy), tmp_path / "checkpoint.pt")
    loaded = load_policy(tmp_path, task="transfer_cube")
    assert not loaded.training and loaded.config == policy.config and loaded.task == "transfer_cube"
    with torch.no_grad():
        torch.testing.assert_close(loaded(data[:3].clone())[keys.ACTION_CHUNK_KEY],
                                   policy(data[:3].clone())[keys.ACTION_CHUNK_KEY], rtol=0, atol=0)
    torch.testing.assert_close(loaded.action_std, policy.action_std)
    with pytest.raises(ValueError, match="trained for task 'transfer_cube', not .*'bimanual_insertion'"):
        load_policy(path, task="bimanual_insertion")
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "nope")


def test_paper_config_is_one_argument_away():
    policy = make_policy("sril", **PAPER_CONFIG)
    cfg = policy.config
    assert (cfg["d_model"], cfg["backbone"], cfg["image_size"], cfg["chunk_size"], cfg["obs"]) == (
        512, "resnet34", [480, 640], 100, "pixels")
    assert policy.module.queries.weight.shape == (100, 512)
