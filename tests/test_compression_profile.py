"""benchmarks/compression_profile.py: kept fractions before and after a demo's success, by hand."""
import pytest
import torch
from benchmark_scripts import load_benchmark

from sril_trl.data.synthetic import synthetic_dataset

compression_profile = load_benchmark("compression_profile")


def test_one_demo_by_hand():
    # 12 steps, first success at step 5 (steps 0..5 lead to it); kept 0, 3, 6, 9, 11
    row = compression_profile.episode_profile([0, 3, 6, 9, 11], 12, 5)
    assert row == {"kept": 5 / 12, "before": 2 / 6, "after": 3 / 6, "max_gap": 3}


def test_stride3_on_synthetic_demos():
    data = synthetic_dataset([10, 7])  # first successes at steps 7 and 5 (the episodes' 8th and 6th steps)
    row = compression_profile.profile(data, "stride3")
    # demo 0 keeps 0, 3, 6, 9: 3 of 8 steps up to the success, 1 of 2 after; demo 1 keeps 0, 3, 6: 2 of 6, 1 of 1
    assert row["before"] == pytest.approx((3 / 8 + 2 / 6) / 2) and row["after"] == pytest.approx((1 / 2 + 1) / 2)
    assert row["kept"] == pytest.approx((4 / 10 + 3 / 7) / 2) and row["max_gap"] == 3 and row["demos"] == 2


def test_a_demo_that_never_succeeds_is_refused():
    data = synthetic_dataset([10])
    data["next", "success"] = torch.zeros_like(data["next", "success"])
    with pytest.raises(ValueError, match=r"^demo 0 never succeeds: its time to success is undefined$"):
        compression_profile.profile(data, "stride3")
