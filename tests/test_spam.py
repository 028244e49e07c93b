"""SPAM downsampling (sril_trl.transforms.spam) against references written from DESIGN §4."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
from scipy.signal import butter, filtfilt
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.transforms import ActionChunkTransform

from sril_trl.data.synthetic import synthetic_dataset, synthetic_episode
from sril_trl.transforms.spam import SPAMDownsample, kept_indices_from_stride

DT = 0.02


# ---------------------------------------------------------------------- reference (numpy/scipy)
def ref_strides(episodes_x, fd=50.0, fm=10.0, fc=2.0, order=2, w=None):
    """DESIGN §4 steps 1-5 written out: per-step mean over running episodes, min-max, dot w,
    butter+filtfilt (padlen min(3(order+1), T-1)), clip, floor(M L) + 1."""
    T = max(len(x) for x in episodes_x)
    D = episodes_x[0].shape[1]
    total, count = np.zeros((T, D)), np.zeros(T)
    for x in episodes_x:
        total[: len(x)] += np.abs(x)
        count[: len(x)] += 1
    mean = total / count[:, None]
    rng = mean.max(0) - mean.min(0)
    norm = np.zeros_like(mean)
    ok = rng > 1e-6
    norm[:, ok] = (mean[:, ok] - mean.min(0)[ok]) / rng[ok]
    w = np.full(D, 1.0 / D) if w is None else np.asarray(w, float) / np.sum(w)
    intention = norm @ w
    b, a = butter(order, fc, fs=fd)
    low = np.clip(filtfilt(b, a, intention, padlen=min(3 * (order + 1), T - 1)), 0, 1)
    return np.floor(fd / fm * low).astype(int) + 1, mean, intention, low


def ref_kept(stride, T):
    kept, k = [0], 0
    while k + stride[k] < T:
        k += stride[k]
        kept.append(k)
    return kept if kept[-1] == T - 1 else kept + [T - 1]


def signals(ep):
    return np.concatenate([ep["action_qvel"].double().numpy(), ep["observation", "eeft"].double().numpy()], 1)


def bell_episode(T, episode=0, seed=0, vmax=2.0):
    """synthetic_episode whose targets move with a known bell velocity profile (slow-fast-slow)
    on every joint and whose gripper torque is a late grasp; TED-consistent."""
    ep = synthetic_episode(T, episode=episode, seed=seed)
    t = torch.arange(T, dtype=torch.float32)
    speed = vmax * torch.sin(math.pi * (t + 0.5) / T) ** 2  # [T]
    sign = torch.where(torch.arange(14) % 2 == 0, 1.0, -1.0)
    v = speed[:, None] * sign  # [T, 14]
    start = ep["observation", "last_action"][0]
    action = start + torch.cumsum(v * DT, 0)
    last_action = torch.cat([start[None], action[:-1]])
    eeft = torch.zeros(T + 1, 2)
    eeft[int(0.7 * T):, 0] = 1.0
    eeft[int(0.7 * T):, 1] = 0.5
    ep["action"], ep["action_qvel"] = action, (action - last_action) / DT
    ep["observation", "last_action"], ep["next", "observation", "last_action"] = last_action, action
    ep["observation", "eeft"], ep["next", "observation", "eeft"] = eeft[:-1], eeft[1:]
    return ep


# ---------------------------------------------------------------------- kept indices / strides
def test_kept_indices_from_stride_by_hand():
    assert kept_indices_from_stride([2, 1, 3, 1, 1, 1, 1]).tolist() == [0, 2, 5, 6]
    assert kept_indices_from_stride([3, 9, 9, 2, 9, 9]).tolist() == [0, 3, 5]  # lands on T-1
    assert kept_indices_from_stride([6, 1, 1]).tolist() == [0, 2]  # T-1 appended
    assert kept_indices_from_stride([1]).tolist() == [0]


@pytest.mark.parametrize("fm,fc,order", [(10.0, 2.0, 2), (5.0, 1.0, 3), (25.0, 4.0, 1)])
def test_episode_mode_matches_formula(fm, fc, order):
    ep = bell_episode(120)
    spam = SPAMDownsample(fm=fm, cutoff_hz=fc, order=order, mode="episode")
    stride, _, intention, low = ref_strides([signals(ep)], fm=fm, fc=fc, order=order)
    prof = spam.profile(ep)
    np.testing.assert_allclose(prof["I"].numpy(), intention, atol=1e-12)
    np.testing.assert_allclose(prof["L"].numpy(), low, atol=1e-12)
    assert prof["stride"].tolist() == stride.tolist()
    assert spam.indices(ep).tolist() == ref_kept(stride, 120)
    # by hand: at the start v ~ 0 and eeft = 0 -> I ~ 0 -> stride 1; mid-transit N(|v|) ~ 1 on
    # the 14 velocity dims and the torques are still 0 -> I ~ 14/16 -> stride floor(M * 0.875) + 1
    peak = math.floor(50.0 / fm * 14 / 16) + 1
    assert stride[0] == 1 and stride.max() == peak and (stride[55:65] == peak).all()


def test_weights_select_dims():
    ep = bell_episode(100)
    w = [0.0] * 14 + [3.0, 1.0]  # torques only: the late grasp step
    spam = SPAMDownsample(weights=w, mode="episode")
    stride, *_ = ref_strides([signals(ep)], w=w)
    prof = spam.profile(ep)
    assert prof["stride"].tolist() == stride.tolist()
    # I is a unit step at t = 70; zero phase: L(70 + j) + L(69 - j) = 1 around it
    assert prof["I"][:70].abs().max() < 1e-12 and (prof["I"][70:] == 1).all()
    low = prof["L"].numpy()
    np.testing.assert_allclose(low[70:80] + low[69:59:-1], 1.0, atol=1e-3)
    assert (stride[:60] == 1).all() and (stride[80:95] == 6).all()


def test_dataset_mode_mean_over_running_episodes():
    lengths = [40, 55, 70]
    data = torch.cat([bell_episode(n, episode=i, seed=i, vmax=1.0 + i) for i, n in enumerate(lengths)])
    spam = SPAMDownsample().fit(data)
    eps = [signals(data[data["episode"] == i]) for i in range(3)]
    stride, mean, intention, _ = ref_strides(eps)
    prof = spam.profile()
    assert prof.shape == (70,) and prof["count"].tolist() == [3] * 40 + [2] * 15 + [1] * 15
    # manual mean at three steps: 3, 2 and 1 running episodes
    for t, running in ((10, [0, 1, 2]), (45, [1, 2]), (60, [2])):
        np.testing.assert_allclose(mean[t], np.mean([np.abs(eps[i][t]) for i in running], 0))
    np.testing.assert_allclose(prof["I"].numpy(), intention, atol=1e-12)
    assert prof["stride"].tolist() == stride.tolist()
    summary = spam.summary(data)
    for i, n in enumerate(lengths):
        kept = ref_kept(stride[:n], n)
        assert spam.indices(data[data["episode"] == i]).tolist() == kept
        assert summary["episodes"][i] == {"episode": i, "original": n, "kept": len(kept), "ratio": len(kept) / n}
    ds = spam.downsample(data)
    for i, n in enumerate(lengths):
        assert ds["step_orig"][ds["episode"] == i].tolist() == ref_kept(stride[:n], n)
    assert summary["kept"] == ds.shape[0] and summary["original"] == sum(lengths)


def test_constant_signals_keep_every_step():
    ep = synthetic_episode(30)
    ep["action_qvel"] = torch.full_like(ep["action_qvel"], 0.3)
    ep["observation", "eeft"] = torch.ones(30, 2)
    prof = SPAMDownsample(mode="episode").profile(ep)
    # all dims constant -> N(x) = 0 -> I = L = 0 -> stride floor(0) + 1 = 1
    assert prof["signal"].abs().sum() == 0 and prof["L"].abs().sum() == 0
    assert prof["stride"].tolist() == [1] * 30


def test_stride_one_is_identity():
    # torques constant and only torques weighted -> stride 1 -> data unchanged (+ step_orig)
    data = synthetic_dataset([12, 9])
    for k in (("observation", "eeft"), ("next", "observation", "eeft")):
        data[k] = torch.zeros_like(data[k])
    spam = SPAMDownsample(weights=[0.0] * 14 + [1.0, 1.0]).fit(data)
    ds = spam.downsample(data)
    assert (ds.exclude("step_orig") == data).all()
    assert ds["step_orig"].tolist() == data["step"].tolist()


def test_short_episodes():
    spam = SPAMDownsample(mode="episode")
    for T in (2, 3, 5, 9):  # shorter than filtfilt's default padlen (9) + 1
        ep = synthetic_episode(T)
        stride, *_ = ref_strides([signals(ep)])
        assert spam.profile(ep)["stride"].tolist() == stride.tolist()
        kept = spam.indices(ep).tolist()
        assert kept[0] == 0 and kept[-1] == T - 1
    one = synthetic_episode(2)[:1]
    assert spam.indices(one).tolist() == [0]


def test_last_step_always_kept():
    ep = bell_episode(100)
    spam = SPAMDownsample(mode="episode")
    stride = spam.profile(ep)["stride"].tolist()
    # the plain recursion would stop before T-1 for some T: T-1 is appended then
    appended = 0
    for T in range(80, 100):
        k = 0
        while k + stride[k] < T:
            k += stride[k]
        appended += k != T - 1
        assert spam.indices(ep[:T]).tolist()[-1] == T - 1
    assert appended > 0


# ---------------------------------------------------------------------- TED layout
def test_downsampled_episode_is_consistent_ted():
    data = torch.cat([bell_episode(90, episode=4), bell_episode(70, episode=7, seed=1)])
    spam = SPAMDownsample().fit(data)
    ds = spam.downsample(data)
    assert ds["episode"].unique_consecutive().tolist() == [4, 7]
    for e in (4, 7):
        src, out = data[data["episode"] == e], ds[ds["episode"] == e]
        T, n = src.shape[0], out.shape[0]
        kept = spam.indices(src)
        nxt = torch.cat([kept[1:], torch.tensor([T])]) - 1
        assert out["step"].tolist() == list(range(n)) and out["step_orig"].tolist() == kept.tolist()
        assert (out["observation", "qpos"] == src["observation", "qpos"][kept]).all()
        assert (out["action"] == src["action"][kept]).all()
        # next observation of kept step i is the observation of kept step i + 1
        assert (out["next", "observation"][:-1] == out["observation"][1:]).all()
        assert (out["next", "observation"][-1] == src["next", "observation"][-1]).all()
        # reward / stage / success: those reached on arriving at k_{i+1} (original next of k_{i+1}-1)
        for k in ("reward", "stage", "success"):
            assert (out["next", k] == src["next", k][nxt]).all()
        # the policy executes kept actions back to back
        assert (out["observation", "last_action"][1:] == out["action"][:-1]).all()
        assert (out["observation", "last_action"][0] == src["observation", "last_action"][0]).all()
        torch.testing.assert_close(out["action_qvel"][1:], (out["action"][1:] - out["action"][:-1]) / DT)
        assert (out["action_qvel"][0] == src["action_qvel"][0]).all()
        # done flags: only the last kept step, root never
        for k in ("done", "terminated", "truncated"):
            assert not out[k].any()
        assert out["next", "done"][:, 0].tolist() == [False] * (n - 1) + [True]
        assert out["next", "terminated"][:, 0].tolist() == [False] * (n - 1) + [True]


def test_replay_buffer_write_path_and_sample_path(tmp_path):
    data = synthetic_dataset([50, 64, 80])
    spam = SPAMDownsample().fit(data)
    expected = spam.downsample(data)
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(500, scratch_dir=tmp_path), transform=spam, batch_size=8)
    for e in range(3):  # one episode at a time == all at once (dataset profile)
        rb.extend(data[data["episode"] == e])
    assert len(rb) == expected.shape[0] < data.shape[0]
    stored = rb[:]
    assert (stored.exclude("index") == expected).all()
    sample = rb.sample()  # the sample path leaves stored rows unchanged
    assert (sample.exclude("index") == expected[sample["index"]]).all()
    assert spam(data) is data


# ---------------------------------------------------------------------- TorchRL composition
@pytest.mark.parametrize("sampler_kwargs", [{"traj_key": "episode"}, {"end_key": ("next", "done")}])
def test_slice_sampler_action_chunks_stay_in_episode(tmp_path, sampler_kwargs):
    torch.manual_seed(0)
    data = synthetic_dataset([60, 75, 90, 45])
    spam = SPAMDownsample().fit(data)
    S, L, K = 48, 8, 4
    rb = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(500, scratch_dir=tmp_path),
        sampler=SliceSampler(slice_len=L, **sampler_kwargs),
        transform=spam,
        batch_size=S * L,
    )
    rb.extend(data)
    store = rb[:]
    batch = ActionChunkTransform(chunk_size=K)(rb.sample().reshape(S, L))
    chunk, pad = batch["vla_action", "chunk"], batch["action_is_pad"]
    idx = batch["index"].reshape(S, L)
    ends_at_episode_end = 0
    for r in range(S):
        ep = store["episode"][idx[r]]
        assert (ep == ep[0]).all()  # a slice never crosses episodes
        assert (idx[r].diff() == 1).all()
        last_of_ep = int((store["episode"] == ep[0]).nonzero().max())
        ends_at_episode_end += int(idx[r, -1]) == last_of_ep
        for j in range(L):
            for h in range(K):
                src = min(j + h, L - 1)  # a row ends at a slice end or at its episode's end
                assert bool(pad[r, j, h]) == (j + h > L - 1)
                assert (chunk[r, j, h] == store["action"][idx[r, src]]).all()
                assert int(store["episode"][idx[r, src]]) == int(ep[0])
    assert ends_at_episode_end > 0
    # a window over the stored data that spans an episode boundary: the stored done flags cut chunks
    bound = int((store["episode"] == 0).sum())
    window = store[bound - 3 : bound + 3].unsqueeze(0)
    w = ActionChunkTransform(chunk_size=3)(window)
    F, T = False, True
    assert w["action_is_pad"][0].tolist() == [[F, F, F], [F, F, T], [F, T, T]] * 2
    assert (w["vla_action", "chunk"][0, 1, 2] == store["action"][bound - 1]).all()


# ---------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"fm": 50.0}, "fm"),
        ({"fm": 60.0}, "fm"),
        ({"fm": 0.0}, "fm"),
        ({"fm": -1.0}, "fm"),
        ({"fd": 0.0}, "fd"),
        ({"cutoff_hz": 25.0}, "Nyquist"),
        ({"cutoff_hz": 0.0}, "cutoff_hz"),
        ({"order": 0}, "order"),
        ({"order": 1.5}, "order"),
        ({"mode": "global"}, "mode"),
        ({"weights": [1.0] * 15 + [-1.0]}, ">= 0"),
        ({"weights": [0.0] * 16}, "all zero"),
        ({"weights": [[1.0] * 16]}, "1-D"),
    ],
)
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SPAMDownsample(**kwargs)


def test_invalid_data():
    data = synthetic_dataset([20, 30])
    with pytest.raises(ValueError, match="length 15, expected 16 = 14 velocity dims"):
        SPAMDownsample(weights=[1.0] * 15).fit(data)
    with pytest.raises(KeyError, match="velocity_key"):
        SPAMDownsample().fit(data.exclude("action_qvel"))
    with pytest.raises(KeyError, match="torque_key"):
        SPAMDownsample(mode="episode").downsample(data.exclude(("observation", "eeft")))
    with pytest.raises(KeyError, match="episode_key"):
        SPAMDownsample().fit(data.exclude("episode"))
    with pytest.raises(ValueError, match="contiguous"):
        SPAMDownsample().fit(torch.cat([data, data[:5]]))
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(100), transform=SPAMDownsample())
    with pytest.raises(RuntimeError, match="not fitted"):
        rb.extend(data)
    spam = SPAMDownsample().fit(data)
    with pytest.raises(ValueError, match="longer than the fitted"):
        spam.downsample(synthetic_dataset([31]))
    with pytest.raises(ValueError, match="single episode"):
        spam.indices(data)
    with pytest.raises(ValueError, match="whole episodes"):
        TensorDictReplayBuffer(storage=LazyMemmapStorage(100), transform=spam).add(data[0])
    with pytest.raises(RuntimeError, match="without an episode"):
        SPAMDownsample(mode="episode").profile()


def test_not_an_env_transform():
    from torchrl.envs import TransformedEnv
    from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

    env = TransformedEnv(ContinuousActionVecMockEnv(), SPAMDownsample(mode="episode"))
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        env.rand_step()


# ---------------------------------------------------------------------- plot and CLI
def test_plot_writes_png(tmp_path):
    path = SPAMDownsample(mode="episode").plot(bell_episode(60), tmp_path / "fig" / "spam.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_downsample(tmp_path):
    from sril_trl.cli import downsample as cli
    from sril_trl.data import load_episodes, load_meta, save_demos

    data = synthetic_dataset([40, 55])
    save_demos(data, tmp_path / "a", {"task": "toy"})
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args(
        ["downsample", "--data", str(tmp_path / "a"), "--out", str(tmp_path / "b"), "--fm", "12.5",
         "--weights", ",".join(["1"] * 14 + ["2", "2"]), "--plot", str(tmp_path / "p.png")]
    )
    assert args.func(args) == 0
    spam = SPAMDownsample(fm=12.5, weights=[1.0] * 14 + [2.0, 2.0]).fit(data)
    stored = load_episodes(tmp_path / "b")
    assert (stored == spam.downsample(data)).all()
    meta = load_meta(tmp_path / "b")
    assert meta["task"] == "toy" and meta["spam"]["params"]["fm"] == 12.5
    assert meta["spam"]["kept"] == stored.shape[0] and meta["spam"]["original"] == 95
    assert [e["episode"] for e in meta["spam"]["episodes"]] == [0, 1]
    assert (tmp_path / "p.png").exists()
    with pytest.raises(ValueError, match="must differ"):  # `sril` prints it as one line (tests/test_cli_errors.py)
        args.func(parser.parse_args(["downsample", "--data", str(tmp_path / "a"), "--out", str(tmp_path / "a")]))
    with pytest.raises(SystemExit):
        parser.parse_args(["downsample", "--data", "a", "--out", "b", "--weights", "1,x"])


@pytest.mark.parametrize("mode", ["dataset", "episode"])
@pytest.mark.parametrize("target", [0.5, 1 / 3, 0.25])
def test_kept_fraction_solves_fm(mode, target):
    data = synthetic_dataset([300, 260, 320], seed=3)
    spam = SPAMDownsample(kept_fraction=target, mode=mode).fit(data)
    kept = spam.summary(data)["kept_ratio"]
    assert abs(kept - target) < 0.01
    # the solved fm is an ordinary SPAM setting: the same fm without kept_fraction keeps the same steps
    plain = SPAMDownsample(fm=spam.fm, mode=mode).fit(data)
    assert plain.summary(data)["kept"] == spam.summary(data)["kept"]
    ref = spam.profile(data[data["episode"] == 0]) if mode == "episode" else spam.profile()
    assert ref["stride"].tolist() == (np.floor(spam.fd / spam.fm * ref["L"].numpy()).astype(int) + 1).tolist()
    assert spam.params()["kept_fraction"] == target and spam.params()["fm"] == spam.fm
    # a smaller fraction needs a lower fm (longer strides)
    assert SPAMDownsample(kept_fraction=target / 2, mode=mode).fit(data).fm < spam.fm


def test_kept_fraction_errors():
    with pytest.raises(ValueError) as err:
        SPAMDownsample(kept_fraction=1.0)
    assert str(err.value) == "kept_fraction must be in (0, 1), got 1.0"
    ep = synthetic_episode(30)
    ep["action_qvel"] = torch.full_like(ep["action_qvel"], 0.3)
    ep["observation", "eeft"] = torch.ones(30, 2)
    with pytest.raises(ValueError) as err:  # constant signals: L = 0, every fm keeps every step
        SPAMDownsample(kept_fraction=0.33).fit(ep)
    assert str(err.value) == ("SPAM cannot keep 33% of these demonstrations: over every fm its intention profile "
                              "keeps 100%..100% of the steps")


def test_spam_p_method_name():
    from sril_trl.data.accelerate import make_accelerator

    spam = make_accelerator("spam33", spam={"cutoff_hz": 3.0})
    assert (spam.kept_fraction, spam.cutoff_hz, spam.method) == (0.33, 3.0, "spam")
    for name in ("spam0", "spam100"):
        with pytest.raises(ValueError, match=rf"^unknown demo acceleration '{name}'"):
            make_accelerator(name)
