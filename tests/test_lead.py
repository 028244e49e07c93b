"""CommandLead: a_t + gain * (a_t - a_{t-1}) on the executed commands, per env, forgotten at reset."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, Transform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from sril_trl import keys
from sril_trl.envs import make_env
from sril_trl.transforms import SRILOffload
from sril_trl.transforms.lead import PREVIOUS_KEY, CommandLead


class _Loop:
    """Drives a lead the way an env does: the previous command travels in the tensordict."""

    def __init__(self, lead, batch=()):
        self.lead, self.batch = lead, torch.Size(batch)
        self.td = lead._reset(None, TensorDict({}, self.batch))

    def command(self, action, reset=None):
        if reset is not None:
            self.td = self.lead._reset(self.td.set("_reset", torch.as_tensor(reset)), self.td.clone())
        sent = self.lead.inv(self.td.set("action", torch.as_tensor(action, dtype=torch.float32)))
        self.td = self.lead._step(sent, TensorDict({}, self.batch))
        return sent["action"]


def _command(loop, action, reset=None):
    return loop.command(action, reset)


def test_lead_against_hand_computed_commands():
    lead = _Loop(CommandLead(gain=2.0, width=2))
    assert _command(lead, [1.0, -1.0]).tolist() == [1.0, -1.0]  # the first command goes as it is
    assert _command(lead, [1.5, -1.0]).tolist() == [2.5, -1.0]  # 1.5 + 2 * 0.5
    assert _command(lead, [1.5, -2.0]).tolist() == [1.5, -4.0]  # the lead uses the plan's last step, not the sent one


def test_gain_zero_is_the_identity_and_a_negative_gain_is_refused():
    lead = _Loop(CommandLead(gain=0.0, width=2))
    for a in ([0.0, 1.0], [3.0, -2.0]):
        assert _command(lead, a).tolist() == a
    with pytest.raises(ValueError, match=r"CommandLead: gain must be >= 0, got -1"):
        CommandLead(gain=-1)


def test_dims_limit_the_lead():
    lead = _Loop(CommandLead(gain=1.0, dims=[0], width=2))
    _command(lead, [0.0, 0.0])
    assert _command(lead, [1.0, 1.0]).tolist() == [2.0, 1.0]


def test_a_partial_reset_forgets_only_the_reset_envs():
    lead = _Loop(CommandLead(gain=1.0, width=1), batch=(2,))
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


class _Sent(Transform):
    """Records each command the base env receives (through a plain function: a clone records too)."""

    def __init__(self, record):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.record = record

    def _inv_call(self, tensordict):
        self.record(tensordict["action"][0].item())
        return tensordict


def test_the_lead_spans_outer_steps_and_offloaded_sub_steps_alike():
    # SRILOffload runs its sub-steps through its parent env, which holds *clones* of the transforms
    # before it: the previous command must travel in the tensordict, or the first command of the next
    # outer step would lead by its difference to the previous outer step's *first* command
    sent = []

    def record(value):
        sent.append(round(value, 6))

    env = TransformedEnv(make_env("transfer_cube", max_steps=12),
                         Compose(_Sent(record), CommandLead(1.0), SRILOffload(4, mode="act_chunk")))
    td = env.reset()
    for plan in ([0.0, 0.1, 0.2, 0.3], [0.5, 0.5, 0.5, 0.5]):
        chunk = torch.zeros(4, keys.ACTION_DIM)
        chunk[:, 0] = torch.tensor(plan)
        td = env.step(td.set(keys.ACTION_CHUNK_KEY, chunk))["next"]
    # 0.0 as it is; 0.1 + 0.1, ...; the second chunk's first command 0.5 + (0.5 - 0.3), then no step
    assert sent == [0.0, 0.2, 0.3, 0.4, 0.7, 0.5, 0.5, 0.5]
    assert td[PREVIOUS_KEY][0].item() == pytest.approx(0.5)
    assert torch.isnan(env.reset()[PREVIOUS_KEY]).all()
