"""Shared benchmark plumbing: timing, a printed table, a JSON file with the machine named."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from capture.datasets import IMAGE_SUFFIXES

RESULTS = Path(__file__).resolve().parent / "results"


def shared_data_dir() -> Path | None:
    """The shared real data (Middlebury, KITTI): ``$RIGD_DATA`` if it is a folder, else
    ``../shared/data`` beside the repository, else None (the caller skips those sets)."""
    env = os.environ.get("RIGD_DATA")
    root = Path(__file__).resolve().parent.parent
    for p in ([Path(env)] if env else []) + [root.parent / "shared" / "data"]:
        if p.is_dir():
            return p
    return None


def eval_data_dir() -> Path | None:
    """The held-out real sets brought in beside the shared data (KITTI 2012 frames, ...;
    docs/RESULTS.md §0, online/weights/README.md): ``$RIGD_EVAL_DATA`` if it is a folder,
    else None (the caller skips those sets). Like every scene under the shared data, they are
    evaluation-only: no training run reads them."""
    env = os.environ.get("RIGD_EVAL_DATA")
    return Path(env) if env and Path(env).is_dir() else None


def thumbnail(img: np.ndarray) -> np.ndarray:
    """A 16×64 grey float thumbnail of an image (any size, grey or colour), for telling the
    same picture apart from another whatever its file format or resolution."""
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return cv2.resize(g.astype(np.float32), (64, 16), interpolation=cv2.INTER_AREA)


def evaluation_thumbnails() -> list[np.ndarray]:
    """Thumbnails of every image under the evaluation data (the shared data and
    ``$RIGD_EVAL_DATA``): what :func:`is_evaluation_image` compares a training image against."""
    out = []
    for root in (shared_data_dir(), eval_data_dir()):
        if root is None:
            continue
        for p in sorted(root.rglob("*")):
            if p.suffix.lower() in IMAGE_SUFFIXES and "disp" not in p.name.lower():
                img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
                if img is not None and min(img.shape) >= 16:
                    out.append(thumbnail(img))
    return out


def is_evaluation_image(img: np.ndarray, thumbs: list[np.ndarray], tol: float = 4.0) -> bool:
    """Whether ``img`` is (a re-encoded or resized copy of) an evaluation image: its thumbnail
    within ``tol`` grey levels (mean absolute difference) of one of ``thumbs``."""
    t = thumbnail(img)
    return any(float(np.abs(t - u).mean()) < tol for u in thumbs)


def time_it(fn: Callable[[], object], repeat: int, warmup: int = 1) -> dict[str, float]:
    """Median / min / mean seconds of ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return {"median_s": ts[len(ts) // 2], "min_s": ts[0], "mean_s": sum(ts) / len(ts), "n": repeat}


def machine() -> dict[str, object]:
    info: dict[str, object] = {
        "python": platform.python_version(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    try:
        import cv2

        info["opencv"] = cv2.__version__
        info["opencv_threads"] = cv2.getNumThreads()
    except ImportError:
        pass
    return info


def report(name: str, columns: list[str], rows: list[list[object]], extra: dict | None = None) -> Path:
    """Print ``rows`` as a table and write them (with the machine) to results/<name>.json."""
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(columns)]
    print("  ".join(h.ljust(w) for h, w in zip(columns, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in cells:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / f"{name}.json"
    doc = {
        "benchmark": name,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(),
        "columns": columns,
        "rows": [dict(zip(columns, r, strict=True)) for r in rows],
        **(extra or {}),
    }
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}")
    return out


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
