import os

# Headless rendering before anything imports MuJoCo's GL context.
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from sril_trl.data.synthetic import synthetic_dataset  # noqa: E402
from sril_trl.modules import compute_stats  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same RNG state, so untrained policies act the same on every run."""
    torch.manual_seed(0)
    np.random.seed(0)


# shared by the policy tests (test_train.py defines its own ``data``)
@pytest.fixture(scope="module")
def data():
    """Two synthetic episodes (8 and 9 steps) with a 24x32 ``top`` image."""
    return synthetic_dataset([8, 9], cameras=("top",), image_size=(24, 32), seed=3)


@pytest.fixture(scope="module")
def stats(data):
    return compute_stats(data)
