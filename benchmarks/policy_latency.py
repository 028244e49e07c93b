"""Chunk-policy inference latency (batch 1) and training throughput (samples/s), as a Markdown table.

Three configurations: ``state`` (no images, d_model 256, K 100), ``cpu-pixels`` (one 120x160 camera,
ResNet18, d_model 256, K 100) and ``paper`` (one 480x640 camera, ResNet34, d_model 512, K 100), for
each preset: ``sril``, ``act``, and the Diffusion Policy baseline sampled with DDPM (10 strided steps,
the preset's default), DDIM (10 steps) and DDPM (100 steps) -- one training measurement serves every sampler (the loss does not sample). Inputs
are random tensors of the right shapes; a training step is loss + backward + gradient clipping +
AdamW step, as in ``sril_trl.train``.

Usage::

    .venv/bin/python benchmarks/policy_latency.py [--presets sril act diffusion-ddpm10 diffusion-ddim10 diffusion-ddpm100]
        [--configs state cpu-pixels paper]
        [--batch-size 8] [--threads 2] [--device cpu] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import torch
from tensordict import TensorDict

from sril_trl import keys
from sril_trl.modules import PAPER_CONFIG, make_loss, make_policy, total_loss

CONFIGS = {
    "state": dict(obs="state", chunk_size=100, d_model=256),
    "cpu-pixels": dict(obs="pixels", chunk_size=100, d_model=256, backbone="resnet18", image_size=(120, 160)),
    "paper": dict(PAPER_CONFIG),
}
#: (warmup, measured) iterations for inference and training, per config
ITERS = {"state": ((3, 20), (2, 10)), "cpu-pixels": ((2, 10), (1, 4)), "paper": ((1, 4), (1, 2))}
#: table row -> (make_policy preset, kwargs overriding the config's; the denoiser has 4 decoder
#: layers in every config, where PAPER_CONFIG's 1 is ACT's)
PRESETS = {
    "sril": ("sril", {}),
    "act": ("act", {}),
    "diffusion-ddpm10": ("diffusion", dict(sampler="ddpm", inference_steps=10, dec_layers=4)),
    "diffusion-ddim10": ("diffusion", dict(sampler="ddim", inference_steps=10, dec_layers=4)),
    "diffusion-ddpm100": ("diffusion", dict(sampler="ddpm", inference_steps=100, dec_layers=4)),
}


def batch(policy, n: int, image_size) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    obs = {"qpos": torch.randn(n, 14, generator=g), "qvel": torch.randn(n, 14, generator=g),
           "eeft": torch.rand(n, 2, generator=g),
           "env_state": torch.randn(n, policy.config["env_state_dim"], generator=g),
           "last_action": torch.randn(n, 14, generator=g)}
    if policy.obs == "pixels":
        h, w = image_size
        obs["image"] = {cam: torch.randint(0, 256, (n, 3, h, w), generator=g, dtype=torch.uint8)
                        for cam in policy.config["cameras"]}
    td = TensorDict({"observation": obs}, batch_size=[n])
    td.set(keys.ACTION_CHUNK_KEY, torch.randn(n, policy.chunk_size, policy.chunk_dim, generator=g))
    td.set(keys.ACTION_IS_PAD_KEY, torch.zeros(n, policy.chunk_size, dtype=torch.bool))
    return td


def timed(fn, warmup: int, iters: int, device) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        out.append(time.perf_counter() - t)
    return out


def measure(name: str, row: str, batch_size: int, device, train_cache: dict) -> dict:
    cfg = CONFIGS[name]
    preset, extra = PRESETS[row]
    torch.manual_seed(0)
    policy = make_policy(preset, **{**cfg, **extra}).to(device)
    image_size = cfg.get("image_size", (120, 160))
    (iw, ii), (tw, ti) = ITERS[name]

    policy.eval()
    one = batch(policy, 1, image_size).exclude(keys.ACTION_CHUNK_KEY, keys.ACTION_IS_PAD_KEY).to(device)
    with torch.no_grad():
        infer = timed(lambda: policy(one.clone()), iw, ii, device)

    if (name, preset) in train_cache:
        train = train_cache[name, preset]
    else:
        train = train_cache[name, preset] = _train_times(policy, batch_size, image_size, tw, ti, device)
    return {
        "config": name, "preset": row, "obs": cfg["obs"],
        "image": "x".join(map(str, image_size)) if cfg["obs"] == "pixels" else "-",
        "backbone": cfg.get("backbone", "resnet18") if cfg["obs"] == "pixels" else "-",
        "d_model": cfg["d_model"], "K": cfg["chunk_size"],
        "params_M": sum(p.numel() for p in policy.parameters()) / 1e6,
        "infer_ms": 1e3 * statistics.median(infer),
        "train_samples_per_s": batch_size / statistics.median(train),
        "iters": f"{ii}/{ti}",
    }


def _train_times(policy, batch_size: int, image_size, tw: int, ti: int, device) -> list[float]:
    policy.train()
    loss_module = make_loss(policy)
    optim = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    data = batch(policy, batch_size, image_size).to(device)

    def step():
        loss = total_loss(loss_module(data))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optim.step()

    return timed(step, tw, ti, device)


def machine(device) -> str:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = f", GPU {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    load = ""
    if hasattr(os, "getloadavg"):
        load = ", load average %.1f (shared machines make timings noisy)" % os.getloadavg()[0]
    return (f"{platform.platform()}, {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} "
            f"with {torch.get_num_threads()} threads{gpu}{load}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--batch-size", type=int, default=8, help="training batch size")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    train_cache: dict = {}
    rows = [measure(name, row, args.batch_size, device, train_cache) for name in args.configs for row in args.presets]
    print(f"Machine: {machine(device)}\n")
    print(f"| config | preset | image | backbone | d_model | K | params (M) | inference ms (batch 1) "
          f"| training samples/s (batch {args.batch_size}) | iters (inf/train) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['preset']} | {r['image']} | {r['backbone']} | {r['d_model']} | {r['K']} "
              f"| {r['params_M']:.1f} | {r['infer_ms']:.1f} | {r['train_samples_per_s']:.1f} | {r['iters']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine(device), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
