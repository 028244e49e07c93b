import os

# Headless rendering before anything imports MuJoCo's GL context.
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same RNG state, so untrained policies act the same on every run."""
    torch.manual_seed(0)
    np.random.seed(0)
