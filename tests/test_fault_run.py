"""The fault run (benchmarks/fault_run.py) on tiny sizes: kill -9 of capture and fine-tuning
leaves no corrupt scene or checkpoint and resume never goes back; SIGTERM exits 0; a short
``--rerun save`` soak is sampled and exits 0. Every wait is on a child's line or its files."""

from __future__ import annotations

from benchmarks.fault_run import FaultRunConfig, run_all, table_rows


def test_fault_run_quick_sizes_lose_nothing(tmp_path):
    cfg = FaultRunConfig(capture=2, finetune=2, sigterm=1, soak_min=4 / 60, sample_s=1.0,
                         max_delay_s=0.3, rig="tiny", daemon_rig="tiny")
    res = run_all(cfg, tmp_path, ["capture", "finetune", "sigterm", "soak"])
    cap, ft, st, so = res["capture"], res["finetune"], res["sigterm"], res["soak"]
    assert cap["scenes"] >= 2 and cap["corrupt"] == 0, cap
    assert cap["stale_tmp_after_restart"] == 0 and cap["other_entries"] == [], cap
    assert ft["corrupt"] == 0 and ft["went_back"] == 0, ft
    assert ft["resumed_at"][1] is not None and ft["final_step"] >= ft["resumed_at"][1], ft
    assert st["exit_codes"] == [0] and st["processes_left"] == 0, st
    assert so["exit_code"] == 0 and so["samples"] >= 1 and so["disk_mb"]["end"] > 0, so
    assert all(row[-1] for row in table_rows(res)), table_rows(res)
