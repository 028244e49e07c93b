"""CommandLead: a_t + gain * (a_t - a_{t-1}) on the executed commands, per env, forgotten at reset."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl import keys
from sril_trl.envs import make_env
from sril_trl.transforms import SRILOffload
from sril_trl.transforms.lead import CommandLead


def _command(lead, action, reset=None):
    td = TensorDict({"action": torch.as_tensor(action, dtype=torch.float32)}, batch_size=torch.as_tensor(action).shape[:-1])
    if reset is not None:
        lead._reset(TensorDict({"_reset": torch.as_tensor(reset)}, td.batch_size), td.empty())
    return lead.inv(td)["action"]


def test_lead_against_hand_computed_commands():
    lead = CommandLead(gain=2.0)
    assert _command(lead, [1.0, -1.0]).tolist() == [1.0, -1.0]  # the first command goes as it is
    assert _command(lead, [1.5, -1.0]).tolist() == [2.5, -1.0]  # 1.5 + 2 * 0.5
    assert _command(lead, [1.5, -2.0]).tolist() == [1.5, -4.0]  # the lead uses the plan's last step, not the sent one


def test_gain_zero_is_the_identity_and_a_negative_gain_is_refused():
    lead = CommandLead(gain=0.0)
    for a in ([0.0, 1.0], [3.0, -2.0]):
        assert _command(lead, a).tolist() == a
    with pytest.raises(ValueError, match=r"CommandLead: gain must be >= 0, got -1"):
        CommandLead(gain=-1)


def test_dims_limit_the_lead():
    lead = CommandLead(gain=1.0, dims=[0])
    _command(lead, [0.0, 0.0])
    assert _command(lead, [1.0, 1.0]).tolist() == [2.0, 1.0]


def test_a_partial_reset_forgets_only_the_reset_envs():
    lead = CommandLead(gain=1.0)
    _command(lead, [[0.0], [0.0]])
    assert _command(lead, [[1.0], [1.0]]).tolist() == [[2.0], [2.0]]
    # env 1 starts a new episode: its first command goes as it is, env 0 keeps its lead
    assert _command(lead, [[2.0], [5.0]], reset=[False, True]).tolist() == [[3.0], [5.0]]
    assert _command(lead, [[2.0], [6.0]]).tolist() == [[2.0], [7.0]]
    # a full reset forgets every env
    assert _command(lead, [[9.0], [9.0]], reset=[True, True]).tolist() == [[9.0], [9.0]]


def test_under_sril_offload_every_executed_command_gets_the_lead():
    env = TransformedEnv(make_env("transfer_cube", max_steps=6),
                         Compose(CommandLead(1.0), SRILOffload(4, mode="act_chunk")))
    check_env_specs(env, seed=0)
    td = env.reset()
    chunk = torch.zeros(4, keys.ACTION_DIM)
    chunk[:, 0] = torch.tensor([0.0, 0.1, 0.2, 0.4])
    td.set(keys.ACTION_CHUNK_KEY, chunk)
    out = env.step(td)
    # the base env's last executed command: the chunk's last action plus its last step (0.4 + 1 * 0.2)
    assert out["next", *keys.LAST_ACTION][0].item() == pytest.approx(0.6)
