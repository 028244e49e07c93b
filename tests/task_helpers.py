"""Helpers shared by the task tests: contacts given by hand, a hold-still action."""
from __future__ import annotations

import numpy as np
import torch

from sril_trl.envs.aloha import START_ARM_POSE


class FakeContacts:
    """Contacts given by geom-name pairs, for checking stage rules without a contact solve."""

    def __init__(self, bound, pairs):
        self._pairs = {frozenset((int(bound.geoms(a)[0]), int(bound.geoms(b)[0]))) for a, b in pairs}

    def touching(self, a, b):
        return any(frozenset((int(i), int(j))) in self._pairs for i in a for j in b)


def hold_action():
    """Both arms hold the start pose, grippers open."""
    return torch.tensor(np.r_[START_ARM_POSE[:6], 1.0, START_ARM_POSE[8:14], 1.0], dtype=torch.float32)
