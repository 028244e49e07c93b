"""Typed configs (sril_trl.modules.config, OffloadConfig, TrainConfig's policy) and the CLI flags derived from them."""
from __future__ import annotations

import argparse
import dataclasses
import json
import re

import pytest
import torch

from sril_trl.cli import build_parser, main
from sril_trl.cli.config_args import add_config_arguments, config_kwargs
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.errors import UserError
from sril_trl.modules import (ACTConfig, DiffusionConfig, PolicyConfig, SRILConfig, load_checkpoint, load_policy,
                              make_policy, policy_checkpoint, policy_config, save_checkpoint)
from sril_trl.modules.config import POLICY_CONFIGS, preset_settings
from sril_trl.train import TrainConfig, train
from sril_trl.transforms.offload import SRILOffload
from sril_trl.transforms.offload_config import OffloadConfig

TINY = dict(chunk_size=4, d_model=16, nheads=2, enc_layers=1)

#: policy.config's keys as checkpoints have always had them (latent_dim and kl_weight for every preset)
CHECKPOINT_KEYS = ["preset", "obs", "chunk_size", "d_model", "nheads", "enc_layers", "dec_layers", "ff_dim", "dropout",
                   "backbone", "backbone_norm", "cameras", "image_size", "latent_dim", "kl_weight", "env_state_dim",
                   "task"]
DIFFUSION_KEYS = ["diffusion_steps", "inference_steps", "sampler", "beta_schedule", "clip_sample"]


# ------------------------------------------------------------------------------------------ defaults, one place
def test_every_default_comes_from_the_configs():
    assert TrainConfig().policy_kwargs()["chunk_size"] == PolicyConfig().chunk_size == 100
    assert TrainConfig().policy_kwargs()["d_model"] == PolicyConfig().d_model == 256
    assert TrainConfig().policy_config == SRILConfig()
    assert make_policy("act", **TINY).config["kl_weight"] == ACTConfig().kl_weight
    assert make_policy("diffusion", **TINY).config["dec_layers"] == DiffusionConfig().dec_layers == 4
    assert make_policy("sril", **TINY).config["dec_layers"] == SRILConfig().dec_layers == 1
    t, cfg = SRILOffload(8), OffloadConfig()
    assert (t.mode, t.m, t.cot, t.mcod, t.delay, t.execution, t.dt) == (
        cfg.mode, cfg.m, cfg.cot, cfg.mcod, cfg.delay, cfg.execution, cfg.dt)
    assert t.mced == OffloadConfig(chunk_size=8).resolved().mced == 5
    assert set(POLICY_CONFIGS) == {"sril", "act", "diffusion"}


def test_policy_config_has_the_checkpoint_keys_and_values():
    for preset in ("sril", "act"):
        config = make_policy(preset, **TINY).config
        # the sril preset's one-factor settings follow the keys checkpoints have always had
        assert list(config) == CHECKPOINT_KEYS + (["hidden_inputs", "loss", "cvae"] if preset == "sril" else [])
        assert (config["latent_dim"], config["kl_weight"], config["ff_dim"], config["backbone_norm"]) == (32, 10.0, 64,
                                                                                                          "batch")
    config = make_policy("diffusion", **TINY).config
    assert list(config) == CHECKPOINT_KEYS + DIFFUSION_KEYS
    assert [config[k] for k in DIFFUSION_KEYS] == [100, 10, "ddpm", "squaredcos_cap_v2", 6.0]


# ------------------------------------------------------------------------------------------ checks
@pytest.mark.parametrize("preset, settings, message", [
    ("nope", {}, "preset must be one of ('sril', 'act', 'diffusion'), got 'nope'"),
    ("sril", dict(obs="rgb"), "obs must be one of ('state', 'pixels'), got 'rgb'"),
    ("sril", dict(backbone="resnet50"), "backbone must be one of ('resnet18', 'resnet34'), got 'resnet50'"),
    ("sril", dict(chunk_size=0), "chunk_size must be an int >= 1, got 0"),
    ("sril", dict(d_model=30, nheads=4), "d_model (30) must be divisible by nheads (4)"),
    ("act", dict(obs="pixels", d_model=18, nheads=2), "d_model must be divisible by 4 in pixel mode (2D sine embedding), "
     "got 18"),
    ("sril", dict(dropout=1.0), "dropout must be in [0, 1), got 1.0"),
    ("act", dict(kl_weight=-1.0), "kl_weight must be >= 0, got -1.0"),
    ("act", dict(latent_dim=0), "latent_dim must be an int >= 1, got 0"),
    ("sril", dict(image_size=(8, 160)), "image_size must be (H, W) with H, W >= 16, got (8, 160)"),
    ("sril", dict(obs="pixels", cameras=()), "cameras must name at least one camera when obs='pixels'"),
    ("diffusion", dict(inference_steps=101), "inference_steps must be an int in [1, diffusion_steps=100], got 101"),
    ("diffusion", dict(d_model=15, nheads=3), "d_model must be even for preset='diffusion' (sinusoidal timestep "
     "embedding), got 15"),
    ("sril", dict(kl_weight=5.0), "kl_weight=5.0 is a setting of the 'act' preset; preset 'sril' has no such setting"),
    ("act", dict(sampler="ddim"), "sampler='ddim' is a setting of the 'diffusion' preset; preset 'act' has no such "
     "setting"),
])
def test_bad_settings_have_exact_messages(preset, settings, message):
    for build in (lambda: policy_config(preset, **settings), lambda: make_policy(preset, **settings)):
        with pytest.raises(ValueError) as err:
            build()
        assert str(err.value) == message
    if preset in POLICY_CONFIGS and set(settings) <= set(POLICY_CONFIGS[preset].__dataclass_fields__):
        with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
            POLICY_CONFIGS[preset](**settings)


def test_unknown_and_other_presets_settings():
    with pytest.raises(TypeError, match=r"^make_policy\(\) got an unexpected keyword argument 'nhead'$"):
        make_policy("act", nhead=4)
    with pytest.raises(TypeError, match="unexpected keyword argument 'latent_dim'"):
        SRILConfig(latent_dim=32)
    # another preset's setting at its default is what policy.config records: accepted (no effect)
    assert policy_config("sril", latent_dim=32, kl_weight=10.0, sampler="ddpm") == SRILConfig()
    assert preset_settings("act", {"nheads": 2, "kl_weight": 1.0, "sampler": "ddim", "nope": 1}) == {
        "nheads": 2, "kl_weight": 1.0, "nope": 1}


# ------------------------------------------------------------------------------------------ dicts and checkpoints
@pytest.mark.parametrize("cfg", [SRILConfig(obs="pixels", cameras=("top", "left"), image_size=(24, 32)),
                                 ACTConfig(chunk_size=7, kl_weight=1.0, pretrained_backbone="x.pt"),
                                 DiffusionConfig(sampler="ddim", inference_steps=5, clip_sample=None)])
def test_dict_round_trip(cfg):
    d = cfg.to_dict()
    assert json.loads(json.dumps(d)) == d and d["preset"] == cfg.preset
    assert PolicyConfig.from_dict(d) == type(cfg).from_dict(d) == cfg
    assert PolicyConfig.from_dict(cfg.checkpoint_dict()) == cfg.resolved().replace(pretrained_backbone=None)
    with pytest.raises(ValueError, match="not"):
        (ACTConfig if cfg.preset != "act" else SRILConfig).from_dict(d)


def test_make_policy_takes_a_config_and_rebuilds_from_its_dict():
    torch.manual_seed(0)
    a = make_policy(ACTConfig(**TINY, kl_weight=2.0))
    torch.manual_seed(0)
    b = make_policy("act", **TINY, kl_weight=2.0)
    assert a.config == b.config and all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))
    assert a.policy_config == ACTConfig(**TINY, kl_weight=2.0).resolved().replace(env_state_dim=7)
    assert make_policy(ACTConfig(**TINY), chunk_size=6).chunk_size == 6
    for preset in ("sril", "act", "diffusion"):
        policy = make_policy(preset, **TINY)
        assert make_policy(**policy.config).config == policy.config  # the documented round trip


def test_a_legacy_checkpoint_config_loads(tmp_path):
    """Older versions recorded whatever was passed: e.g. `sril train --kl-weight 5` wrote kl_weight 5 into a sril
    policy's config (where it changed nothing). Such a stored config loads; the setting is dropped."""
    policy = make_policy("sril", **TINY, task="transfer_cube")
    ckpt = policy_checkpoint(policy)
    ckpt["config"].update(kl_weight=5.0, latent_dim=8)
    save_checkpoint(ckpt, tmp_path / "old.pt")
    loaded = load_policy(tmp_path / "old.pt", task="transfer_cube")
    assert loaded.config == {**ckpt["config"], "kl_weight": 10.0, "latent_dim": 32}
    assert all(torch.equal(x, y) for x, y in zip(loaded.state_dict().values(), policy.state_dict().values()))
    with pytest.raises(ValueError, match="latent_dim=8 is a setting of the 'act' preset"):
        make_policy(**ckpt["config"])  # passed as settings, the same dict is refused


# ------------------------------------------------------------------------------------------ offload
def test_offload_config():
    cfg = OffloadConfig(mode="act_te", delay=2, execution="async")
    t = SRILOffload.from_config(cfg, chunk_size=10)
    assert t.config == SRILOffload(10, mode="act_te", delay=2, execution="async").config
    assert SRILOffload(**dataclasses.asdict(dataclasses.replace(cfg, chunk_size=10))).config == t.config
    assert t.offload_config == dataclasses.replace(cfg, chunk_size=10).resolved()
    for settings, message in [(dict(cot=0.0), r"^SRILOffload: cot must be in \(0, 1\], got 0.0$"),
                              (dict(mcod=0), r"^SRILOffload: mcod must be >= 1, got 0$"),
                              (dict(mode="fast"), r"^SRILOffload: unknown mode 'fast'"),
                              (dict(chunk_size=4, mced=5), r"^SRILOffload: mced must be in \[1, 4\], got 5$"),
                              (dict(delay=-1), r"^SRILOffload: delay must be an int >= 0 or 'measured', got -1$"),
                              (dict(dt=0.0), r"^SRILOffload: dt must be > 0, got 0.0$")]:
        with pytest.raises(ValueError, match=message):
            OffloadConfig(**settings)


# ------------------------------------------------------------------------------------------ TrainConfig
def test_train_config_nests_a_typed_policy(tmp_path):
    data = synthetic_dataset([12, 12, 12])
    loop = dict(data=data, steps=2, batch_size=4, eval_every=2, progress=False)
    typed = TrainConfig(**loop, policy=ACTConfig(**TINY, dropout=0.0), out=str(tmp_path / "typed"))
    flat = TrainConfig(**loop, preset="act", chunk_size=4, d_model=16, out=str(tmp_path / "flat"),
                       policy=dict(nheads=2, enc_layers=1, dropout=0.0))
    assert (typed.preset, typed.chunk_size, typed.d_model) == ("act", 4, 16)
    assert typed.policy_config == ACTConfig(**TINY, dropout=0.0) == flat.policy_config
    assert set(typed.to_json()) == set(flat.to_json()) and isinstance(typed.to_json()["policy"], dict)
    resumed = TrainConfig(**{k: v for k, v in typed.to_json().items() if k != "data"})
    assert resumed.policy_config == typed.policy_config
    a, b = load_checkpoint(train(typed)), load_checkpoint(train(flat))
    assert a["config"] == b["config"]
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    with pytest.raises(ValueError, match="^TrainConfig: chunk_size=5 but policy is a ACTConfig with chunk_size=4$"):
        TrainConfig(policy=ACTConfig(**TINY), chunk_size=5)
    with pytest.raises(ValueError, match="^d_model \\(16\\) must be divisible by nheads \\(3\\)$"):
        TrainConfig(d_model=16, policy={"nheads": 3})  # checked when made, before any data is read


# ------------------------------------------------------------------------------------------ CLI
#: `sril train`'s policy flags before they were derived from the configs: flag -> (nargs, type, choices)
OLD_TRAIN_POLICY_FLAGS = {
    "--obs": (None, None, ("state", "pixels")), "--chunk-size": (None, int, None), "--d-model": (None, int, None),
    "--nheads": (None, int, None), "--enc-layers": (None, int, None), "--dec-layers": (None, int, None),
    "--ff-dim": (None, int, None), "--dropout": (None, float, None), "--backbone": (None, None, ("resnet18", "resnet34")),
    "--pretrained-backbone": (None, None, None), "--cameras": ("+", None, None), "--image-size": ("+", None, None),
    "--kl-weight": (None, float, None), "--sampler": (None, None, ("ddpm", "ddim")),
    "--inference-steps": (None, int, None),
}


def _subparser(command):
    return next(a for a in build_parser()._actions if a.dest == "command").choices[command]


def test_train_flags_keep_their_spelling_and_form():
    actions = {a.option_strings[0]: a for a in _subparser("train")._actions if a.option_strings}
    for flag, (nargs, kind, choices) in OLD_TRAIN_POLICY_FLAGS.items():
        action = actions[flag]
        assert (action.nargs, action.type, action.default) == (nargs, kind, None), flag
        assert (set(action.choices) if action.choices else None) == (set(choices) if choices else None), flag
    assert actions["--image-size"].metavar == "HxW"


def test_train_flags_give_the_same_train_config():
    from sril_trl.cli.train import config_from_args

    parser = build_parser()

    def config(*argv):
        return config_from_args(parser.parse_args(["train", "--data", "d", *argv]))

    assert config("--nheads", "4") == TrainConfig(data="d", policy={"nheads": 4}, out="runs/train")
    got = config("--preset", "act", "--obs", "pixels", "--chunk-size", "5", "--d-model", "32", "--kl-weight", "2",
                 "--cameras", "top", "left", "--image-size", "24", "32", "--enc-layers", "1")
    assert got == TrainConfig(data="d", preset="act", obs="pixels", chunk_size=5, d_model=32,
                              policy={"enc_layers": 1, "cameras": ["top", "left"], "image_size": [24, 32],
                                      "kl_weight": 2.0})
    assert config("--preset", "diffusion", "--sampler", "ddim").policy == {"sampler": "ddim"}


def test_another_presets_flag_is_refused(capsys):
    assert main(["train", "--data", "d", "--kl-weight", "5"]) == 2
    assert capsys.readouterr().err.strip() == (
        "sril train: kl_weight=5.0 is a setting of the 'act' preset; preset 'sril' has no such setting")


def test_config_arguments_helper():
    parser = argparse.ArgumentParser()
    dests = add_config_arguments(parser, (PolicyConfig, DiffusionConfig), only=("image_size", "cameras", "sampler"),
                                 defaults={"sampler": "ddim"})
    assert dests == ["image_size", "cameras", "sampler"]
    args = parser.parse_args(["--image-size", "96x128", "--cameras", "top,left", "right"])
    assert config_kwargs(args, (PolicyConfig, DiffusionConfig)) == {
        "cameras": ["top", "left", "right"], "image_size": [96, 128], "sampler": "ddim"}
    with pytest.raises(UserError, match="image size must look like HxW"):
        config_kwargs(parser.parse_args(["--image-size", "96-128"]), PolicyConfig)
    with pytest.raises(ValueError, match="no field"):
        add_config_arguments(argparse.ArgumentParser(), PolicyConfig, only=("kl_weight",))


def test_demo_flags_keep_the_demo_bench_config(monkeypatch, tmp_path):
    import sril_trl.evaluation.bench as bench

    seen = []

    def stop(cfg, command=""):
        seen.append(cfg)
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "run_bench", stop)
    assert main(["demo", "--out", str(tmp_path), "--jobs", "1"]) == 130
    cfg = seen[0]
    assert (cfg.chunk_size, cfg.d_model, cfg.policy) == (50, 128, {"nheads": 4, "enc_layers": 2, "ff_dim": 256})
    assert list(cfg.policy) == ["nheads", "enc_layers", "ff_dim"]  # summary.json's order
    main(["demo", "--out", str(tmp_path), "--jobs", "1", "--nheads", "2", "--dropout", "0.0"])
    assert seen[1].policy == {"nheads": 2, "enc_layers": 2, "ff_dim": 256, "dropout": 0.0}


def test_the_offload_flags_are_spelled_alike_by_every_command():
    from sril_trl.cli import build_parser
    from sril_trl.cli.bench import config_from_args as bench_config
    from sril_trl.cli.eval import offload_kwargs

    parser = build_parser()
    flags = ["--m", "-0.02", "--cot", "0.7", "--mced", "3", "--mcod", "5"]
    expected = {"m": -0.02, "cot": 0.7, "mced": 3, "mcod": 5}
    assert offload_kwargs(parser.parse_args(["eval", "--run", "r", "--task", "transfer_cube", *flags])) == expected
    assert offload_kwargs(parser.parse_args(["sweep-cot", "--run", "r", "--task", "transfer_cube", *flags])) == expected
    bench = parser.parse_args(["bench", "--offload", '{"cot": 0.5, "mced": 2}', "--cot", "0.7"])
    assert bench_config(bench).offload == {"cot": 0.7, "mced": 2}  # a flag overrides the JSON
    sweep = parser.parse_args(["latency-sweep", "--task", "transfer_cube", "--act-run", "a", *flags])
    assert offload_kwargs(sweep) == expected
    assert offload_kwargs(parser.parse_args(["eval", "--run", "r", "--task", "transfer_cube"])) == {}
