"""benchmarks/offload_cost.py: SRIL rows paired with the same checkpoint's W/O SIL rows, pooled by hand."""
import json

import pytest
from benchmark_scripts import load_benchmark

cost = load_benchmark("offload_cost")


def row(variant, successes, gains="firm", seed=0, train_data="resimulated", calls=20.0, episodes=50):
    return {"task": "bimanual_stack", "variant": variant, "downsample": "stride3", "gains": gains,
            "train_data": train_data, "train_gains": gains if train_data == "resimulated" else "stock",
            "train_seed": seed, "episodes": episodes, "successes": successes, "policy_calls_mean": calls,
            "steps_mean": 125.0, "offload": {"cot": 0.7} if variant == "sril_act" else {}}


def test_pairs_share_checkpoint_servos_and_episodes():
    bench = {"config": {"steps": 30000}, "rows": [
        row("sril_act", 40), row("sril_act_no_sil", 44, calls=125.0),               # a pair: -4 / 50
        row("sril_act", 30, seed=1), row("sril_act_no_sil", 25, seed=1),            # a pair: +5 / 50
        row("sril_act", 30, gains="stock", train_data="recorded"),                  # no W/O SIL of its own
        row("sril_act_no_sil", 45, gains="stock", seed=1, train_data="recorded", episodes=20),
        row("act_te", 48),
    ]}
    merged = {"rows": [dict(r, source="x") for r in bench["rows"]], "config": {}}  # a merge: copies, skipped
    pairs = cost.offload_pairs({"b30k": bench, "merged": merged})
    assert [(p["seed"], p["with"], p["without"], p["difference"], p["calls_fraction"]) for p in pairs] == [
        (0, 40, 44, -0.08, 0.16), (1, 30, 25, 0.1, 0.16)]
    p = cost.pooled(pairs)
    assert (p["n"], p["lost"], p["gained"], p["min"], p["max"]) == (2, 1, 1, -0.08, 0.1)
    assert p["mean"] == pytest.approx(0.01)
    table = cost.offload_table(pairs)
    assert table.startswith("2 pairs (the same checkpoint, servos and reported episodes with and without "
                            "offloading): mean difference +1.0 points")
    assert "| `b30k` | 30000 | bimanual_stack | sril_act | stride3 | firm | resimulated | 0 | 0.7 | 0.16 | 44/50 | " \
           "40/50 | -8 |" in table.splitlines()[4]  # largest loss first


def test_no_pairs_is_one_line(tmp_path, capsys):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "summary.json").write_text(json.dumps({"config": {}, "rows": [row("act_te", 40)]}))
    assert cost.main(["--results", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"offload_cost: no pair of rows with and without offloading under {tmp_path}\n"
