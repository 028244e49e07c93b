"""Training (sril_trl.train, `sril train`): chunk sampling, loss decrease, checkpoints/resume, errors, open loop."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import ActionChunkTransform
from torchrl.envs.utils import check_env_specs

from sril_trl import keys
from sril_trl.data.synthetic import synthetic_dataset
from sril_trl.modules import load_checkpoint, load_policy, make_policy
from sril_trl.evaluation.open_loop import rollout_open_loop
from sril_trl.train import ChunkDataset, TrainConfig, episode_segments, train

TINY_POLICY = {"nheads": 2, "enc_layers": 1, "dropout": 0.0}


def config(data, out, **kw):
    base = dict(data=data, out=str(out), steps=6, batch_size=8, chunk_size=4, d_model=16, lr=1e-3,
                policy=dict(TINY_POLICY), eval_every=3, ckpt_every=2, log_every=2, progress=False)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def data():
    return synthetic_dataset([12, 15, 10], seed=1)


def test_chunks_equal_action_chunk_transform_per_episode(data):
    k = 6
    target_keys = ["action", "action_qvel"]
    ds = ChunkDataset(data, torch.arange(data.shape[0]), chunk_size=k, target_keys=target_keys,
                      obs_keys=[keys.QPOS])
    got = ds.get(torch.arange(data.shape[0]))
    start = 0
    for n in (12, 15, 10):
        ep = data[start : start + n]
        window = TensorDict({"action": torch.cat([ep["action"], ep["action_qvel"]], -1)[None]}, [1, n])
        ref = ActionChunkTransform(chunk_size=k)(window)
        torch.testing.assert_close(got[keys.ACTION_CHUNK_KEY][start : start + n], ref[keys.ACTION_CHUNK_KEY][0])
        assert torch.equal(got[keys.ACTION_IS_PAD_KEY][start : start + n], ref[keys.ACTION_IS_PAD_KEY][0])
        start += n
    torch.testing.assert_close(got[keys.QPOS], data[keys.QPOS])
    seg, last = episode_segments(data)
    assert seg.tolist() == [0] * 12 + [1] * 15 + [2] * 10 and last[:12].eq(11).all()


@pytest.mark.parametrize("preset", ["sril", "act"])
def test_few_steps_lower_the_training_loss(preset, tmp_path):
    data = synthetic_dataset([30, 30, 30], seed=2)
    cfg = config(data, tmp_path, preset=preset, steps=40, batch_size=16, chunk_size=5, d_model=32,
                 policy={"nheads": 4, "enc_layers": 1, "dropout": 0.0}, log_every=5, eval_every=40)
    train(cfg)
    log = json.loads((tmp_path / "log.json").read_text())
    losses = [e["loss"] for e in log["train"]]
    assert len(losses) == 8 and losses[-1] < 0.5 * losses[0]
    assert [e["step"] for e in log["val"]] == [0, 40]
    if preset == "act":
        assert all(e["loss_kl"] >= 0 for e in log["train"])


def test_checkpoint_contents_and_load(data, tmp_path):
    path = train(config(data, tmp_path, preset="act", task="transfer_cube"))
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 6 and ckpt["preset"] == "act" and ckpt["task"] == "transfer_cube"
    assert ckpt["obs"] == {"obs": "state", "cameras": ["top"], "image_size": [120, 160]}
    assert ckpt["train_config"]["data"].startswith("<in-memory") and ckpt["data_dir"] is None
    assert {"optimizer", "rng", "stats", "state_dict", "config"} <= set(ckpt)
    assert (tmp_path / "best.pt").exists() and (tmp_path / "config.json").exists()
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind
    policy = load_policy(tmp_path, task="transfer_cube")
    assert not policy.training and policy.chunk_size == 4
    # the stats are those of the training episodes only (one of the 3 is held out)
    n_train = data.shape[0] - int((data["episode"] == _val_episode(ckpt)).sum())
    assert n_train in (22, 25, 27)
    with pytest.raises(ValueError, match="not the requested task 'bimanual_insertion'"):
        load_policy(tmp_path, task="bimanual_insertion")


def _val_episode(ckpt):
    gen = torch.Generator().manual_seed(ckpt["train_config"]["seed"])
    return torch.randperm(3, generator=gen)[0].item()


def test_resume_continues_from_the_saved_step(data, tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    train(config(data, full, preset="sril"))
    train(config(data, part, preset="sril", steps=3))
    assert load_checkpoint(part)["step"] == 3
    with pytest.raises(FileExistsError, match="resume"):
        train(config(data, part, preset="sril", steps=6))
    with pytest.raises(ValueError, match="d_model"):
        train(config(data, part, preset="sril", steps=6, d_model=32, resume=True))
    train(config(data, part, preset="sril", steps=6, resume=True))
    assert load_checkpoint(part)["step"] == 6
    a, b = load_policy(full).state_dict(), load_policy(part).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # same weights as the uninterrupted run
    log = json.loads((part / "log.json").read_text())
    assert [e["step"] for e in log["train"]] == [2, 3, 4, 6]
    assert [e["step"] for e in log["val"]] == [0, 3, 6]


def test_save_at_keeps_learning_curve_points_from_one_training(data, tmp_path):
    train(config(data, tmp_path / "curve", preset="act", save_at=[2, 5]))
    assert sorted(p.name for p in (tmp_path / "curve" / "steps").iterdir()) == ["2", "5"]
    point = tmp_path / "curve" / "steps" / "5"
    assert load_checkpoint(point)["step"] == 5 and "optimizer" not in load_checkpoint(point)
    assert json.loads((point / "config.json").read_text())["save_at"] == [2, 5]
    train(config(data, tmp_path / "five", preset="act", steps=5))  # the same weights as a 5-step training
    a, b = load_policy(point).state_dict(), load_policy(tmp_path / "five").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match=r"^save_at: every step must be an int in 1..steps=6, got \[0, 7\]$"):
        train(config(data, tmp_path / "bad", save_at=[0, 3, 7]))


def test_clear_errors(data, tmp_path):
    with pytest.raises(ValueError, match="no.*image|has none"):
        train(config(data, tmp_path / "a", obs="pixels"))
    with pytest.raises(ValueError, match="chunk_size=16 is longer than every episode.*15"):
        train(config(data, tmp_path / "b", chunk_size=16))
    with pytest.raises(KeyError, match="action_qvel"):
        train(config(data.exclude("action_qvel"), tmp_path / "c", preset="sril"))
    with pytest.raises(ValueError, match="val_episodes"):
        train(config(data, tmp_path / "d", val_episodes=3))


def test_cli_trains_from_a_dataset_dir_and_resumes(tmp_path):
    from sril_trl.cli import main
    from sril_trl.data import save_demos

    demos = tmp_path / "demos"
    save_demos(synthetic_dataset([9, 9], cameras=("top",), image_size=(24, 32)), demos,
               {"task": "transfer_cube", "obs": "pixels", "cameras": ["top"], "image_size": [24, 32]})
    run = tmp_path / "run"
    argv = ["train", "--data", str(demos), "--preset", "act", "--obs", "pixels", "--steps", "2",
            "--batch-size", "2", "--chunk-size", "3", "--d-model", "16", "--nheads", "2", "--enc-layers", "1",
            "--image-size", "24", "32", "--out", str(run), "--eval-every", "2", "--no-progress"]
    assert main(argv) == 0
    ckpt = load_checkpoint(run)
    assert ckpt["task"] == "transfer_cube" and ckpt["data_dir"] == str(demos) and ckpt["step"] == 2
    assert ckpt["config"]["image_size"] == [24, 32] and ckpt["config"]["obs"] == "pixels"
    assert main(["train", "--out", str(run), "--resume", "--steps", "3", "--save-at", "3", "--no-progress"]) == 0
    assert load_checkpoint(run)["step"] == 3 and load_checkpoint(run / "steps" / "3")["step"] == 3
    assert main(["train", "--data", str(demos), "--out", str(run), "--steps", "3", "--no-progress"]) == 2


class ToyArmEnv(EnvBase):
    """The robot reaches each commanded joint target; stage = steps // 2 (max 4), success at step 7."""

    def __init__(self, max_steps=20):
        super().__init__(batch_size=())
        self.max_steps = max_steps
        obs = Composite(qpos=Unbounded(14), qvel=Unbounded(14), eeft=Unbounded(2), env_state=Unbounded(7),
                        last_action=Unbounded(14))
        self.observation_spec = Composite(observation=obs)
        self.action_spec = Bounded(-10.0, 10.0, (14,))
        self.reward_spec = Unbounded(1)
        self.state_spec = Composite(skip_render=Bounded(0, 1, (1,), dtype=torch.bool))
        self.observation_spec["stage"] = Unbounded(1, dtype=torch.int64)
        self.observation_spec["success"] = Bounded(0, 1, (1,), dtype=torch.bool)
        self.observation_spec["rendered"] = Bounded(0, 1, (1,), dtype=torch.bool)
        self.actions, self.renders = [], []

    def _obs(self, qpos):
        obs = {"qpos": qpos, "qvel": torch.zeros(14), "eeft": torch.zeros(2), "env_state": torch.ones(7) * self.t,
               "last_action": qpos.clone()}
        return obs

    def _reset(self, td):
        self.t = 0
        self.actions, self.renders = [], []
        return TensorDict({"observation": self._obs(torch.zeros(14)), "stage": torch.zeros(1, dtype=torch.int64),
                           "success": torch.zeros(1, dtype=torch.bool), "rendered": torch.ones(1, dtype=torch.bool),
                           "done": torch.zeros(1, dtype=torch.bool), "terminated": torch.zeros(1, dtype=torch.bool),
                           "skip_render": torch.zeros(1, dtype=torch.bool)})

    def _step(self, td):
        self.t += 1
        action = td["action"].clone()
        self.actions.append(action)
        skip = td.get("skip_render", None)
        rendered = not (skip is not None and bool(skip))
        self.renders.append(rendered)
        success = self.t >= 7
        return TensorDict({"observation": self._obs(action), "reward": torch.full((1,), float(min(self.t // 2, 4))),
                           "stage": torch.tensor([min(self.t // 2, 4)]), "success": torch.tensor([success]),
                           "rendered": torch.tensor([rendered]), "done": torch.tensor([success]),
                           "terminated": torch.tensor([success])})

    def _set_seed(self, seed):
        return seed


def test_rollout_open_loop_executes_each_chunk(tmp_path):
    env = ToyArmEnv()
    check_env_specs(env)
    torch.manual_seed(0)
    policy = make_policy("sril", chunk_size=3, d_model=16, nheads=2, enc_layers=1).eval()
    result = rollout_open_loop(policy, env)
    assert result == {"success": True, "steps": 7, "stage": 3, "policy_calls": 3, "rendered": 2}
    # inference at steps 0, 3, 6; only the steps whose next observation is read render
    assert env.renders == [False, False, True, False, False, True, False]
    # executed actions = the first 14 dims of the chunk predicted from the observation at the call
    obs_at = {0: torch.zeros(14)}
    obs_at.update({s: env.actions[s - 1] for s in (3, 6)})
    for start, qpos in obs_at.items():
        td = TensorDict({"observation": env._obs(qpos)}, [])
        td["observation", "env_state"] = torch.ones(7) * start
        chunk = policy(td)[keys.ACTION_CHUNK_KEY][:, :14]
        for i in range(min(3, 7 - start)):
            torch.testing.assert_close(env.actions[start + i], chunk[i])
    with pytest.raises(ValueError, match="max_steps"):
        env.max_steps = None
        rollout_open_loop(policy, env)


def test_rollout_open_loop_on_the_simulator():
    envs = pytest.importorskip("sril_trl.envs")
    env = envs.make_env("transfer_cube", obs="state", seed=0, max_steps=12)
    td = env.reset()
    policy = make_policy("act", chunk_size=5, d_model=16, nheads=2, enc_layers=1,
                         env_state_dim=td["observation", "env_state"].shape[-1])
    result = rollout_open_loop(policy, env)
    assert result["steps"] == 12 and result["policy_calls"] == math.ceil(12 / 5) and not result["success"]
