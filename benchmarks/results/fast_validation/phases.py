"""Experiment: stride-3 demos at every phase (3x the accelerated demos), re-simulated on high servos."""
import sys, json, logging
import numpy as np, torch
from pathlib import Path
from sril_trl.data import load_demos, load_meta, save_demos
from sril_trl.data.resimulate import resimulate_demos
from sril_trl.transforms.downsample import StrideDownsample, kept_indices_from_stride
from sril_trl.envs import ServoGains
logging.basicConfig(level=logging.INFO)
task, out, stride = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
raw = Path(f"runs/bench/fast/data/{task}")
data = load_demos(raw)[:].exclude("index")
meta = dict(load_meta(raw))

class Phase(StrideDownsample):
    def __init__(self, stride, phase):
        super().__init__(stride); self.phase = phase
    def kept_indices(self, data, episodes):
        res = []
        for ep in episodes:
            k = list(range(self.phase, ep.length, self.stride))
            if k[0] != 0: k = [0] + k
            if k[-1] != ep.length - 1: k.append(ep.length - 1)
            res.append(np.asarray(k))
        return res
parts = []
for p in range(stride):
    d = Phase(stride, p).downsample(data)
    d.set("episode", d.get("episode") + 1000 * p)
    parts.append(d)
cat = torch.cat(parts)
gains = ServoGains.resolve("high")
res, report = resimulate_demos(cat, meta["task"], gains=gains, progress=False)
print(report["kept"], report["episodes"])
meta["downsample"] = {"params": {"method": "stride_phases", "stride": stride}, "resimulated": report}
meta["gains"] = gains.to_dict()
save_demos(res, out, meta, overwrite=True)
