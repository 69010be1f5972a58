"""make_results' ``liveview`` section: the live view's figures (issue 12) from bench_live_loop's
JSON (benchmarks/results/bench_live_loop.json, written by ``python -m benchmarks.bench_live_loop``;
this does not rerun it): grab → Rerun latency p50 / p95 / max (s) and where it goes, .rrd MB per
minute, ``rerun rrd verify`` / ``rrd stats``, each beside its target, and the run's conditions."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
P95_TARGET_S = 0.5  # issue 12: grab → Rerun p95 on the sim rig at 640×480 while training runs
MB_PER_MIN_TARGET = 10.0  # issue 12: .rrd size per minute of live run
SPLIT = (("to_show", "grab → set in hand"), ("infer", "inference + hand-over"),
         ("in_stream", "in the stream"), ("log", "colour maps + JPEG + log"))


def _s(x, spec: str = ".2f") -> str:
    """A number as ``spec``, "–" for a measurement the JSON lacks (older runs, no CLI)."""
    return format(x, spec) if isinstance(x, int | float) else "–"


def _met(ok: bool | None) -> str:
    return "–" if ok is None else ("yes" if ok else "**no**")


def liveview_lines(doc: dict) -> list[str]:
    """The table's lines for one bench_live_loop JSON document."""
    lv = doc["live"]
    p95, mb = lv.get("e2e_p95_s"), lv.get("rrd_mb_per_min")
    verify, stats = lv.get("rrd_verify", "–"), lv.get("rrd_optimized", "not checked")
    lines = ["| measure | value | target | met |", "|---|---|---|---|",
             f"| grab → Rerun log p50 / p95 / max, s ({lv.get('n_latency', '–')} frames) | "
             f"{_s(lv.get('e2e_median_s'))} / {_s(p95)} / {_s(lv.get('e2e_max_s'))} | "
             f"p95 ≤ {P95_TARGET_S} | {_met(p95 <= P95_TARGET_S if p95 is not None else None)} |"]
    med, hi = lv.get("breakdown_median_s", {}), lv.get("breakdown_p95_s", {})
    if med:
        names = " / ".join(label for _, label in SPLIT)
        lines.append(f"| split p50 (p95), s: {names} | "
                     + " / ".join(f"{_s(med.get(k))} ({_s(hi.get(k))})" for k, _ in SPLIT)
                     + " | | |")
    lines += [f"| .rrd MB per minute of live run | {_s(mb, '.1f')} | ≤ {MB_PER_MIN_TARGET:g} | "
              f"{_met(mb <= MB_PER_MIN_TARGET if mb is not None else None)} |",
              f"| `rerun rrd verify` | {verify} | ok | {_met(verify == 'ok')} |",
              f"| `rerun rrd stats`: not called unoptimized | {stats} | ok | "
              f"{_met(stats.startswith('ok') if stats != 'not checked' else None)} |"]
    st = doc.get("settings", {})
    cond = [f"sim {st.get('image', '?')}", f"{doc.get('duration_s', '?'):g} s live run",
            f"live scale {st.get('live_scale', '?')}", f"rate {st.get('rate_hz', '?')} Hz",
            f"JPEG {st.get('jpeg_quality', '?')}", f"depth ≤ {st.get('depth_width', '?')} px",
            f"load {_s(lv.get('load_avg_1min'), '.1f')} (1-min) on "
            f"{doc.get('machine', {}).get('cores', '?')} cores", doc.get("date", "")]
    lines.append(f"| conditions | {', '.join(cond)} | | |")
    return lines


def section_liveview(ctx) -> dict:
    """The live-view table (``<!-- table:liveview -->``) from bench_live_loop.json."""
    p = RESULTS / "bench_live_loop.json"
    if not p.is_file():
        print("[liveview] skipped: no benchmarks/results/bench_live_loop.json", flush=True)
        return {}
    doc = json.loads(p.read_text())
    ctx.table("liveview", liveview_lines(doc))
    return {"p95_s": doc["live"].get("e2e_p95_s"), "mb_per_min": doc["live"].get("rrd_mb_per_min")}
