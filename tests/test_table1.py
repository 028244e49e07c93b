"""The paper's Table I transcription, the paper-layout table, and the pixel bench path."""
import json

import pytest

from sril_trl.cli import main
from sril_trl.evaluation.bench import BenchConfig, run_bench
from sril_trl.evaluation.table1 import (PAPER_TABLE_I, PAPER_TASKS, PAPER_VARIANTS, merge_rows, paper_cells,
                                        paper_layout_table, pooled_cells)


def test_the_transcription_has_the_papers_30_cells():
    cells = paper_cells()
    assert len(cells) == 30 and len({(t, v) for t, v, _ in cells}) == 30
    assert [t for t, *_ in PAPER_TASKS] == list(PAPER_TABLE_I)
    for _, _, (a, b, cost) in cells:
        assert 0 <= a <= 1 and 0 <= b <= 1 and cost > 0
    # spot checks against the printed table (one per task)
    assert PAPER_TABLE_I["transfer_cube"]["act_te"] == (0.9434, 0.9433, 12.46)
    assert PAPER_TABLE_I["bimanual_extraction"]["sril"] == (0.9804, 0.9804, 4.76)
    assert PAPER_TABLE_I["bimanual_stack"]["act_chunk"] == (0.9434, 0.9091, 24.55)
    assert PAPER_TABLE_I["bimanual_insertion"]["sril_no_sil"] == (0.9213, 0.5618, 13.44)
    assert PAPER_TABLE_I["transfer_restore"]["diffusion"] == (0.2325, 0.0398, 29.76)
    assert PAPER_TABLE_I["bimanual_restore"]["act_te"] == (0.5957, 0.5319, 23.96)


def _row(variant, seed, success, lift, loop, downsample=None, gains="stock", task="transfer_cube", episodes=50):
    downsample = downsample or ("spam" if variant.startswith("sril") else "none")
    return {"task": task, "variant": variant, "train_seed": seed, "downsample": downsample, "gains": gains,
            "episodes": episodes, "success_rate": success, "stage_rates": {"Lift": lift, "Transfer": success},
            "loop_time_s": loop, "robot_time_s": loop, "policy_calls_mean": 10.0}


def test_cells_pool_the_seeds_and_speed_ups_use_their_own_runs_act():
    run_a = {"rows": [_row("act_te", 0, 0.9, 1.0, 4.0), _row("act_te", 1, 0.8, 1.0, 6.0),
                      _row("sril", 0, 0.7, 0.9, 2.0), _row("sril", 1, 0.5, 0.8, 3.0)]}
    # a second run that re-trained ACT: its act_te rows are not shown (run_a's are) but are DP's reference
    run_b = {"rows": [_row("act_te", 0, 0.6, 1.0, 8.0), _row("diffusion", 0, 0.4, 0.5, 10.0)]}
    rows = merge_rows([run_a, run_b])
    assert [(r["variant"], r["source"], r["shown"]) for r in rows][-2:] == [("act_te", 1, False), ("diffusion", 1, True)]
    act = pooled_cells(rows, "transfer_cube", ("act_te", "none", "stock"))
    assert act["episodes"] == 100 and act["rates"]["Transfer"] == pytest.approx(0.85) and act["loop_time_s"] == 5.0
    lo, hi = act["ci95"]["Transfer"]  # Wilson, 85 of 100
    assert (round(lo, 3), round(hi, 3)) == (0.767, 0.907)
    table = paper_layout_table(rows, extra=[("sril", "stride3", "high")])
    lines = {line.split(" | ")[0]: line for line in table.splitlines()}
    # ours (paper): rates pooled over the two seeds, loop time averaged, speed-up 5.0 / 2.5
    assert lines["| SRIL"] == ("| SRIL | 85.0% (94.3%) | 60.0% (94.3%) | 2.50s (4.51s) | 2.00x (2.76x) |")
    assert lines["| Diffusion Policy"].endswith("| 10.00s (20.15s) | 0.80x (0.62x) |")  # 8.0 / 10.0: run_b's ACT
    assert lines["| SRIL [stride3, high]"] == "| SRIL [stride3, high] | - | - | - | - |"
    assert "Mean speed-up vs ACT of SRIL over 1 task(s): 2.00x (paper's SRIL, same tasks: 2.76x)." in table


def test_sril_table1_writes_the_table_and_names_bad_input(tmp_path, capsys):
    summary = tmp_path / "s.json"
    summary.write_text(json.dumps({"command": "sril bench", "rows": [_row("act_te", 0, 0.9, 1.0, 4.0)]}))
    assert main(["table1", str(summary), "--out", str(tmp_path / "t")]) == 0
    table = (tmp_path / "t" / "table.md").read_text()
    assert "| ACT | 100.0% (94.3%) | 90.0% (94.3%) | 4.00s (12.46s) | 1.00x (1.00x) |" in table
    assert "| transfer_cube | ACT | Lift 100.0% | 93%-100% | Transfer 90.0% | 79%-96% | 50 | 1 |" in table
    capsys.readouterr()
    assert main(["table1", str(tmp_path / "nope.json")]) == 2
    assert capsys.readouterr().err.strip() == f"sril table1: no bench summary at {tmp_path / 'nope.json'}"
    assert main(["table1", str(summary), "--extra", "sril:stride3"]) == 2
    assert capsys.readouterr().err.strip() == (
        "sril table1: --extra 'sril:stride3': expected VARIANT:DOWNSAMPLE:GAINS, e.g. sril:stride3:high")


def test_the_pixel_bench_runs_on_the_same_path(tmp_path):
    cfg = BenchConfig(name="px", tasks=["transfer_cube"], variants=["act_te", "sril"], obs="pixels",
                      image_size=(32, 40), train_seeds=[0], demos=2, episodes=1, max_steps=40, steps=2, batch_size=2,
                      chunk_size=5, d_model=16, policy={"nheads": 2, "enc_layers": 1},
                      root=str(tmp_path / "results"), cache=str(tmp_path / "cache"))
    summary = run_bench(cfg)
    assert [r["variant"] for r in summary["rows"]] == ["act_te", "sril"]
    for row in summary["rows"]:
        assert row["episodes"] == 1 and set(row["stage_rates"]) == {"Lift", "Transfer"}
        assert {"loop_time_s", "robot_time_s", "policy_calls_mean", "rendered_frames_mean"} <= set(row)
    report = json.loads((tmp_path / "results" / "px" / "evals" / "transfer_cube" / "act_te_s0.json").read_text())
    assert report["policy"]["obs"] == "pixels"
    episode = report["episodes"][0]
    # act_te calls the policy on a rendered frame at every control step (+ the frame after the last step)
    assert episode["control_steps"] == episode["policy_calls"] == 40 and episode["rendered_frames"] == 41
    assert report["summary"]["loop_time_s"] is None  # no success: costs are over successful episodes
    meta = json.loads((tmp_path / "cache" / "px" / "data" / "transfer_cube" / "meta.json").read_text())
    assert meta["obs"] == "pixels" and list(meta["image_size"]) == [32, 40]
