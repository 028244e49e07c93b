"""The sril preset's one-factor settings: hidden inputs (zeroed after normalization), the L1 chunk loss and ACT's CVAE."""
import pytest
import torch
from tensordict import TensorDict

from sril_trl.modules import load_policy, make_loss, make_policy, total_loss
from sril_trl.modules.checkpoint import policy_checkpoint, save_checkpoint


def batch(seed=0, n=3, K=4):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return TensorDict({"observation": {"qpos": r(n, 14), "qvel": r(n, 14), "eeft": r(n, 2), "env_state": r(n, 7),
                                       "last_action": r(n, 14)},
                       "vla_action": {"chunk": r(n, K, 28)}, "action_is_pad": torch.zeros(n, K, dtype=torch.bool)},
                      batch_size=[n])


def tiny(**kw):
    torch.manual_seed(0)
    return make_policy("sril", chunk_size=4, d_model=16, nheads=2, enc_layers=1, env_state_dim=7, **kw).eval()


@pytest.mark.parametrize("hidden", [("last_action",), ("qvel", "eeft")])
def test_a_hidden_input_does_not_change_the_chunk(hidden):
    td, other = batch(0), batch(0)
    for name in hidden:
        other["observation", name] = torch.randn_like(other["observation", name]) * 5
    seen, blind = tiny(), tiny(hidden_inputs=hidden)
    key = ("vla_action", "chunk")
    with torch.no_grad():
        assert torch.equal(blind(td.clone())[key], blind(other.clone())[key])
        assert not torch.allclose(seen(td.clone())[key], seen(other.clone())[key])


def test_l1_loss_is_the_std_scaled_absolute_error():
    td = batch(1)
    for name, p in (("mse", 2), ("l1", 1)):
        policy = tiny(loss=name)
        loss = total_loss(make_loss(policy)(td.clone()))
        with torch.no_grad():
            pred = policy(td.clone())["vla_action", "chunk"]
        expected = ((pred - td["vla_action", "chunk"]) / policy.module.chunk_std).abs().pow(p).mean()
        assert loss.item() == pytest.approx(expected.item(), rel=1e-5), name


def test_cvae_loss_is_the_reconstruction_plus_weighted_kl():
    td = batch(2)
    for name, p in (("mse", 2), ("l1", 1)):
        policy = tiny(cvae=True, loss=name).train()
        torch.manual_seed(5)
        out = make_loss(policy)(td.clone())
        # the same forward pass by hand: the posterior sample needs the same RNG draw
        torch.manual_seed(5)
        ref = policy(td.clone())
        pred, mu, log_var = ref["vla_action", "chunk"], ref["mu"], ref["log_var"]
        recon = ((pred - td["vla_action", "chunk"]) / policy.module.chunk_std).abs().pow(p).mean()
        kl = (-0.5 * (1 + log_var - mu.pow(2) - log_var.exp())).sum(-1).mean()
        assert mu.shape == (3, 32)
        assert out["loss_reconstruction"].item() == pytest.approx(recon.item(), rel=1e-5), name
        assert out["loss_kl"].item() == pytest.approx(kl.item(), rel=1e-5), name
        assert total_loss(out).item() == pytest.approx(recon.item() + 10.0 * kl.item(), rel=1e-5), name


def test_cvae_at_inference_decodes_z_zero():
    policy = tiny(cvae=True)
    td = batch(3)
    key = ("vla_action", "chunk")
    with torch.no_grad():
        chunk = policy(td.clone())[key]
        # z = 0 whatever the target chunk: the target is not read in eval mode
        other = td.clone()
        other[key] = torch.randn_like(other[key]) * 5
        assert torch.equal(policy(other)[key], chunk)
        inputs = policy.inputs(td)
        by_hand, _, _ = policy.module(*inputs, latent=torch.zeros(3, 32))
    assert torch.equal(by_hand, chunk)
    assert "mu" not in policy(td.clone()).keys()
    # without the CVAE the network has no latent token (3 tokens: state, last_action, env_state)
    assert tiny().module.token_pos.weight.shape[0] == 3 and policy.module.token_pos.weight.shape[0] == 4


def test_the_settings_survive_a_checkpoint(tmp_path):
    policy = tiny(hidden_inputs=["last_action"], loss="l1", cvae=True)
    save_checkpoint(policy_checkpoint(policy), tmp_path / "checkpoint.pt")
    loaded = load_policy(tmp_path / "checkpoint.pt")
    assert loaded.config["hidden_inputs"] == ("last_action",) and loaded.config["loss"] == "l1"
    assert loaded.config["cvae"] is True and loaded.module.cvae
    assert loaded.module.hidden_inputs == ("last_action",)
    td = batch(4)
    with torch.no_grad():
        assert torch.equal(loaded(td.clone())["vla_action", "chunk"], policy(td.clone())["vla_action", "chunk"])
    # a checkpoint from before the settings existed loads with the paper's network and loss
    old = policy_checkpoint(tiny())
    del old["config"]["hidden_inputs"], old["config"]["loss"], old["config"]["cvae"]
    save_checkpoint(old, tmp_path / "old.pt")
    loaded = load_policy(tmp_path / "old.pt")
    assert loaded.config["hidden_inputs"] == () and loaded.config["loss"] == "mse" and loaded.config["cvae"] is False


@pytest.mark.parametrize("kwargs, message", [
    ({"hidden_inputs": ("qpos",)}, "hidden_inputs: 'qpos' is not an input the sril network can hide; expected some "
     "of ('qvel', 'eeft', 'last_action')"),
    ({"hidden_inputs": ("qvel", "qvel")}, "hidden_inputs must be distinct, got ['qvel', 'qvel']"),
    ({"loss": "huber"}, "loss must be one of ('mse', 'l1'), got 'huber'"),
    ({"cvae": "yes"}, "cvae must be True or False, got 'yes'"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError) as err:
        tiny(**kwargs)
    assert str(err.value) == message


def test_the_train_flags():
    from sril_trl.cli import build_parser
    from sril_trl.cli.train import policy_arguments

    args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--hidden-inputs", "last_action",
                                      "qvel", "--loss", "l1", "--cvae"])
    assert policy_arguments(args) == {"hidden_inputs": ["last_action", "qvel"], "loss": "l1", "cvae": True}


def test_train_with_the_cvae_logs_its_kl(tmp_path):
    import json

    from sril_trl.data.synthetic import synthetic_dataset
    from sril_trl.modules.config import SRILConfig
    from sril_trl.train import TrainConfig, train

    cfg = SRILConfig(chunk_size=4, d_model=16, nheads=2, enc_layers=1, cvae=True)
    path = train(TrainConfig(data=synthetic_dataset([12, 12, 12]), policy=cfg, steps=4, batch_size=4, log_every=2,
                             eval_every=4, out=str(tmp_path), progress=False))
    log = json.loads((tmp_path / "log.json").read_text())
    assert [e["step"] for e in log["train"]] == [2, 4]
    for entry in log["train"]:
        # the logged total is the reconstruction plus ACT's weight 10 times the KL
        assert entry["loss"] == pytest.approx(entry["loss_reconstruction"] + 10.0 * entry["loss_kl"], rel=1e-5)
        assert entry["loss_kl"] > 0
    assert load_policy(path).config["cvae"] is True
