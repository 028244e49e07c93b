"""benchmarks/network_ablation.py: the factors' settings, the shared caches, pooled rows and the table."""
import json

import pytest
from benchmark_scripts import load_benchmark


def _ablation():
    return load_benchmark("network_ablation")


def test_each_factor_changes_one_setting_and_builds():
    from sril_trl.modules.config import SRILConfig

    ablation = _ablation()
    args = ablation.parse_args(["--smoke", "--factors", ",".join(ablation.FACTORS)])
    for factor in ablation.FACTORS:
        cfg = ablation.bench_config(args, factor).policy_config("sril")
        changed = {k for k, v in cfg.settings().items() if v != getattr(SRILConfig(**cfg.settings()), k)}
        assert changed == set(), factor  # the config round-trips
        base = ablation.bench_config(args, "none").policy_config("sril")
        diff = {k for k in cfg.settings() if getattr(cfg, k) != getattr(base, k)}
        assert diff == set(ablation.FACTORS[factor]), factor
    # ACT's network gets none of the sril-only settings
    act = ablation.bench_config(args, "cvae").policy_config("act")
    assert type(act).__name__ == "ACTConfig"
    assert ablation.bench_config(args, "none").eval_seed == 200_000


def test_unknown_factor_is_one_clear_line(capsys):
    with pytest.raises(SystemExit) as err:
        _ablation().parse_args(["--factors", "none,dropout"])
    assert err.value.code == 2
    assert "--factors: 'dropout' is not a factor; expected some of none, no_last_action" in capsys.readouterr().err


def test_seed_cache_shares_data_and_act_runs(tmp_path):
    ablation = _ablation()
    source = tmp_path / "source"
    (source / "data" / "transfer_cube").mkdir(parents=True)
    (source / "data" / "transfer_cube" / "meta.json").write_text("{}")
    for run in ("act_stride3_high_s0", "sril_stride3_high_s0", "act_unfinished"):
        (source / "runs" / "transfer_cube" / run).mkdir(parents=True)
    for run in ("act_stride3_high_s0", "sril_stride3_high_s0"):
        (source / "runs" / "transfer_cube" / run / "checkpoint.pt").write_text(run)
    work = tmp_path / "ablation_l1"
    ablation.seed_cache(work, source, "l1")
    # the dataset is the same file (a hard link), ACT's finished run is copied, the sril network is not
    assert (work / "data" / "transfer_cube" / "meta.json").stat().st_ino == \
        (source / "data" / "transfer_cube" / "meta.json").stat().st_ino
    assert sorted(p.name for p in (work / "runs" / "transfer_cube").iterdir()) == ["act_stride3_high_s0"]
    none = tmp_path / "ablation_none"
    ablation.seed_cache(none, source, "none")
    assert sorted(p.name for p in (none / "runs" / "transfer_cube").iterdir()) == [
        "act_stride3_high_s0", "sril_stride3_high_s0"]


def test_merge_pools_the_seeds_with_a_wilson_interval():
    ablation = _ablation()
    rows = [dict(factor="l1", task="t", variant="sril_no_sil", train_seed=s, episodes=20, successes=k, steps_mean=m)
            for s, k, m in ((0, 12, 100.0), (1, 6, 120.0))]
    (merged,) = ablation.merge(rows)
    assert (merged["successes"], merged["episodes"], merged["per_seed"]) == (18, 40, [12, 6])
    assert merged["success_rate"] == 0.45 and merged["steps_mean"] == 110.0
    # Wilson, z = 1.96, p = 0.45, n = 40: centre 0.4544, half-width 0.1473
    lo, hi = merged["success_ci95"]
    assert lo == pytest.approx(0.3071, abs=1e-3) and hi == pytest.approx(0.6017, abs=1e-3)
    text = ablation.table([merged], ["t"])
    assert text.splitlines()[2] == "| l1 | 45% (31-60), 18/40 | - |"


def test_smoke_run(tmp_path):
    ablation = _ablation()
    out = tmp_path / "out"
    argv = ["--smoke", "--tasks", "transfer_cube", "--factors", "none,cvae", "--cache", str(tmp_path / "cache"),
            "--out", str(out)]
    assert ablation.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert sorted((r["factor"], r["variant"]) for r in summary["rows"]) == [
        ("cvae", "sril_act_no_sil"), ("cvae", "sril_no_sil"), ("none", "sril_act_no_sil"), ("none", "sril_no_sil")]
    # the cvae factor trained its own sril network and reused the ACT network of the first factor
    cvae_runs = tmp_path / "cache" / "ablation_cvae" / "runs" / "transfer_cube"
    assert json.loads((cvae_runs / "sril_stride3_high_s0" / "config.json").read_text())["policy"]["cvae"] is True
    act = "act_stride3_high_s0"
    assert (cvae_runs / act / "checkpoint.pt").read_bytes() == \
        (tmp_path / "cache" / "ablation_none" / "runs" / "transfer_cube" / act / "checkpoint.pt").read_bytes()
