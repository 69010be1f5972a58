"""make_results' ``liveview`` section (benchmarks/liveview_results.py): bench_live_loop's JSON
→ the live-view table of docs/RESULTS.md, each figure beside its issue-12 target."""

from __future__ import annotations

from benchmarks import make_results
from benchmarks.liveview_results import liveview_lines

DOC = {
    "date": "2026-12-16T10:00:00+0000", "machine": {"cores": 2}, "duration_s": 60.0,
    "settings": {"image": "640x480", "live_scale": 4, "rate_hz": 2.0, "jpeg_quality": 60,
                 "depth_width": 320},
    "live": {"e2e_median_s": 0.33, "e2e_p95_s": 0.61, "e2e_max_s": 0.68, "n_latency": 63,
             "breakdown_median_s": {"to_show": 0.12, "infer": 0.2, "in_stream": 0.007,
                                    "log": 0.018},
             "breakdown_p95_s": {"to_show": 0.24, "infer": 0.31, "in_stream": 0.02, "log": 0.07},
             "rrd_mb_per_min": 4.3, "rrd_verify": "ok",
             "rrd_optimized": "ok: 36 chunks, lower bound 36", "load_avg_1min": 4.66},
}


def test_each_figure_stands_beside_its_target_with_the_verdict():
    rows = {ln.split(" | ")[0].lstrip("| "): ln for ln in liveview_lines(DOC)[2:]}
    lat = next(v for k, v in rows.items() if k.startswith("grab → Rerun log"))
    assert "0.33 / 0.61 / 0.68" in lat and "p95 ≤ 0.5" in lat and lat.endswith("| **no** |")
    assert "(63 frames)" in lat
    split = next(v for k, v in rows.items() if k.startswith("split p50"))
    assert "0.20 (0.31)" in split  # inference: p50 (p95)
    size = next(v for k, v in rows.items() if k.startswith(".rrd MB"))
    assert "| 4.3 | ≤ 10 | yes |" in size
    assert rows["`rerun rrd stats`: not called unoptimized"].endswith("| yes |")
    cond = rows["conditions"]
    assert "live scale 4" in cond and "load 4.7 (1-min) on 2 cores" in cond


def test_an_older_json_without_the_split_or_stats_still_renders():
    old = {"live": {"e2e_median_s": 0.58, "e2e_p95_s": 0.76, "rrd_mb_per_min": 11.2,
                    "rrd_verify": "ok"}, "duration_s": 60.0}
    lines = liveview_lines(old)
    assert not any(ln.startswith("| split") for ln in lines)
    assert any("| 11.2 | ≤ 10 | **no** |" in ln for ln in lines)
    assert any("not checked | ok | – |" in ln for ln in lines)


def test_only_liveview_fills_its_table_and_leaves_the_rest(tmp_path):
    md = tmp_path / "RESULTS.md"
    md.write_text("intro\n<!-- table:liveview -->\nold\n<!-- /table:liveview -->\n"
                  "<!-- table:bench -->\nkept\n<!-- /table:bench -->\n")
    assert make_results.main(["--only", "liveview", "--work", str(tmp_path / "w"),
                              "--out", str(tmp_path)]) == 0
    text = md.read_text()
    assert "old" not in text and "| measure | value | target | met |" in text
    assert "<!-- table:bench -->\nkept\n" in text
