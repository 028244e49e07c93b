"""PhaseDownsample (phase-aware strides labelled by SPAM's intention) against an independent reference."""
import json

import numpy as np
import pytest
import torch
from scipy.signal import butter, filtfilt
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from sril_trl.data import load_meta, save_demos
from sril_trl.data.accelerate import downsample_dataset, make_accelerator
from sril_trl.data.synthetic import synthetic_episode
from sril_trl.transforms import ChainDownsample, PhaseDownsample, StrideDownsample


def phased_episode(speeds, episode=0, seed=0):
    """An episode whose target joint speed is ``speeds[t]`` on every joint (gripper torques zero), its targets
    ``a[t] = sum_{s <= t} speeds[s] / 50`` consistent with it (``v[t] = (a[t] - a[t - 1]) * 50``)."""
    speeds = torch.as_tensor(speeds, dtype=torch.float64)
    ep = synthetic_episode(len(speeds), episode=episode, seed=seed)
    velocity = speeds.unsqueeze(-1).expand(len(speeds), 14)
    action = velocity.cumsum(0) / 50.0
    ep["action"] = action.float()
    ep["observation", "last_action"] = torch.cat([torch.zeros(1, 14), action[:-1]], 0).float()
    ep["action_qvel"] = velocity.float().clone()
    ep["observation", "eeft"] = torch.zeros(len(speeds), 2)
    return ep


def reference_indices(speeds, precise, casual, quantile):
    """SPAM's per-episode intention written out by hand (min-max, mean, Butterworth 2 Hz, clip), thresholded
    at its quantile, strides walked as eq. 6 (no run smoothing: call with min_segment=1)."""
    x = np.abs(np.asarray(speeds, dtype=np.float64))
    intention = (x - x.min()) / (x.max() - x.min()) * 14 / 16  # 14 speed dims of 16, torques constant -> 0
    b, a = butter(2, 2.0, fs=50.0)
    low = np.clip(filtfilt(b, a, intention, padlen=min(9, len(x) - 1)), 0, 1)
    stride = np.where(low <= np.quantile(low, quantile), precise, casual)
    kept, t = [0], 0
    while t + stride[t] < len(x):
        t += stride[t]
        kept.append(t)
    return kept if kept[-1] == len(x) - 1 else kept + [len(x) - 1]


SPEEDS = [0.1] * 40 + [1.0] * 50 + [0.2] * 30 + [0.8] * 40  # precise, casual, precise, casual


@pytest.mark.parametrize("precise, casual, quantile", [(2, 4, 0.5), (2, 5, 0.4), (1, 3, 0.6)])
def test_indices_match_reference(precise, casual, quantile):
    ep = phased_episode(SPEEDS)
    phase = PhaseDownsample(precise, casual, quantile=quantile, min_segment=1)
    assert phase.indices(ep).tolist() == reference_indices(SPEEDS, precise, casual, quantile)


def test_precise_phases_get_the_short_stride():
    ep = phased_episode(SPEEDS)
    phase = PhaseDownsample(2, 4)
    labels = phase.labels(ep).numpy()
    # the slow segments are precise and the fast ones casual, away from the low-pass's transitions
    assert labels[5:35].all() and not labels[48:82].any() and labels[95:115].all() and not labels[128:155].any()
    kept = phase.indices(ep).numpy()
    gaps = np.diff(kept)
    assert set(gaps[kept[:-1] < 35].tolist()) == {2} and set(gaps[(kept[:-1] > 48) & (kept[:-1] < 78)]) == {4}
    # kept fraction: about quantile / precise + (1 - quantile) / casual = 0.375
    assert abs(len(kept) / len(SPEEDS) - 0.375) < 0.03


def test_run_smoothing_removes_flicker():
    speeds = [0.1] * 30 + [1.0] * 30
    speeds[10:12] = [1.0, 1.0]  # a 2-step burst inside the precise phase
    raw = PhaseDownsample(2, 4, min_segment=1, spam={"cutoff_hz": 20.0}).labels(phased_episode(speeds)).numpy()
    smooth = PhaseDownsample(2, 4, min_segment=5, spam={"cutoff_hz": 20.0}).labels(phased_episode(speeds)).numpy()
    assert not raw[10:12].any() and smooth[:28].all()


def test_by_name_replay_buffer_and_chain():
    phase = make_accelerator("phase2-5", phase={"quantile": 0.4})
    assert repr(phase) == "PhaseDownsample(precise_speed=2, casual_speed=5, quantile=0.4, min_segment=5)"
    params = json.loads(json.dumps(phase.params()))
    assert params["method"] == "phase" and params["precise_speed"] == 2 and params["casual_speed"] == 5
    assert params["intention"]["cutoff_hz"] == 2.0
    data = torch.cat([phased_episode(SPEEDS, episode=0), phased_episode(SPEEDS[::-1], episode=1, seed=1)], 0)
    expected = [phase.indices(data[data["episode"] == e]).tolist() for e in (0, 1)]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(400), transform=phase)
    rb.extend(data)
    assert rb[:]["step_orig"].tolist() == expected[0] + expected[1]
    assert phase.summary(data)["kept"] == len(rb)
    chain = make_accelerator("idle+phase2-4")
    assert isinstance(chain, ChainDownsample) and chain.method == "idle+phase2-4"
    assert chain.indices(data[data["episode"] == 0]).tolist() == PhaseDownsample(2, 4).indices(
        data[data["episode"] == 0]).tolist()  # no pauses: the idle stage keeps every step


def test_the_quantile_in_the_name():
    phase = make_accelerator("phase2-6q25")
    assert (phase.precise_speed, phase.casual_speed, phase.quantile) == (2, 6, 0.25)
    assert make_accelerator("phase2-6q25", phase={"quantile": 0.4}).quantile == 0.25  # the name wins
    ep = phased_episode(SPEEDS)
    assert phase.indices(ep).tolist() == reference_indices(SPEEDS, 2, 6, 0.25)


def test_downsample_dataset_records_the_method(tmp_path):
    data = torch.cat([phased_episode(SPEEDS, episode=0), phased_episode(SPEEDS, episode=1, seed=1)], 0)
    save_demos(data, tmp_path / "raw", {"task": "transfer_cube"})
    summary = downsample_dataset(tmp_path / "raw", tmp_path / "fast", make_accelerator("phase2-4"))
    record = load_meta(tmp_path / "fast")["downsample"]
    assert record["params"]["method"] == "phase" and record["kept"] == summary["kept"]
    assert summary["kept"] == 2 * len(PhaseDownsample(2, 4).indices(phased_episode(SPEEDS)))
    # at matched compression it keeps fewer steps than stride2 and more than stride3
    assert StrideDownsample(3).summary(data)["kept"] < summary["kept"] < StrideDownsample(2).summary(data)["kept"]


@pytest.mark.parametrize("kwargs, message", [
    ({"precise_speed": 0}, "precise_speed must be an integer >= 1, got 0"),
    ({"casual_speed": 2.5}, "casual_speed must be an integer >= 1, got 2.5"),
    ({"quantile": 1.0}, "quantile must be in (0, 1), got 1.0"),
    ({"min_segment": True}, "min_segment must be an integer >= 1, got True"),
    ({"spam": {"fm": 5.0, "mode": "dataset"}},
     "PhaseDownsample: spam parameters ['fm', 'mode'] do not apply (each episode's own intention profile labels "
     "its phases)"),
])
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError) as err:
        PhaseDownsample(**kwargs)
    assert str(err.value) == message


def test_bad_names():
    for name in ("phase0-4", "phase2", "phase2-", "phase2-6q0", "phase2-6q100", "phase2-6q"):
        with pytest.raises(ValueError, match=rf"^unknown demo acceleration '{name}'; expected 'spam', 'spamP'"):
            make_accelerator(name)
