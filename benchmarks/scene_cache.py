"""A disk cache of rendered training scenes (benchmarks/train_default.py ``--scene-cache``).

Rendering the 600 stage-2 sim scenes with their proxies takes 8–9 min on a 2-core CPU, and a
long run is restarted every session (a process ends with it): the cache turns that start-up
into a read of a few GB. A scene list is stored under a key that hashes what made it — the
caller's parameters, the source of every module that renders or proxies a scene, and the
OpenCV / numpy versions (SGBM's output is theirs) — so a code change can never serve stale
scenes: it misses and renders afresh.

Layout: ``<root>/<key>/meta.json`` (names, scales, stats) + ``<i>.npz`` per scene. A list is
written to ``<key>.tmp-<pid>`` and renamed when complete, so a run killed while writing leaves
no half list that a later run would read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

import cv2
import numpy as np

from online.adapt import ProxiedScene

ROOT = Path(__file__).resolve().parent.parent
#: the modules whose code decides a rendered, proxied scene (folders: every .py below)
SOURCES = ("capture/sim", "capture/multiview.py", "online/proxy.py", "online/sgbm.py",
           "online/guide.py", "online/regions.py", "online/adapt.py")
FORMAT = 1


def source_digest(paths: Iterable[str] = SOURCES, extra: str = "") -> str:
    """sha256 over the text of ``paths`` (relative to the repository; folders: their .py
    files in name order), ``extra`` (e.g. a function's source) and the library versions."""
    h = hashlib.sha256(f"{FORMAT} cv2 {cv2.__version__} numpy {np.__version__}\n".encode())
    for rel in paths:
        p = ROOT / rel
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            h.update(f.relative_to(ROOT).as_posix().encode() + b"\0" + f.read_bytes())
    h.update(extra.encode())
    return h.hexdigest()


def cache_key(params: dict, digest: str) -> str:
    """The folder name of a scene list: its parameters (JSON-able) and the code digest."""
    text = json.dumps(params, sort_keys=True) + digest
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _arrays(s: ProxiedScene) -> dict[str, np.ndarray]:
    arrays = {f"image_{v}": img for v, img in s.images.items()}
    arrays.update(proxy=s.proxy, keep=s.keep)
    if s.hint is not None:
        arrays.update(hint=s.hint, hint_keep=s.hint_keep)
    if s.extra.get("gt") is not None:
        arrays["gt"] = s.extra["gt"]
    return arrays


def save_scenes(folder: Path, scenes: list[ProxiedScene]) -> None:
    """Write ``scenes`` to ``folder`` (which must not exist), atomically as a whole."""
    tmp = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    meta = []
    for i, s in enumerate(scenes):
        np.savez(tmp / f"{i}.npz", **_arrays(s))
        meta.append({"name": s.name, "scales": s.scales, "stats": s.extra.get("stats", {})})
    (tmp / "meta.json").write_text(json.dumps(meta))
    tmp.rename(folder)


def load_scenes(folder: Path) -> list[ProxiedScene]:
    """The scenes :func:`save_scenes` wrote to ``folder``."""
    meta = json.loads((folder / "meta.json").read_text())
    out = []
    for i, m in enumerate(meta):
        with np.load(folder / f"{i}.npz") as z:
            a = {k: z[k] for k in z.files}
        images = {k.removeprefix("image_"): v for k, v in a.items() if k.startswith("image_")}
        s = ProxiedScene(m["name"], images, m["scales"], a["proxy"], a["keep"],
                         hint=a.get("hint"), hint_keep=a.get("hint_keep"))
        s.extra = {"gt": a.get("gt"), "stats": m["stats"]}
        out.append(s)
    return out


def cached_scenes(root: Path | None, params: dict, make: Callable[[], list[ProxiedScene]],
                  digest: str | None = None) -> list[ProxiedScene]:
    """``make()``'s scenes, read from ``root`` when a list of the same ``params`` and code
    digest is there, else made and stored. ``root`` None: no cache, just ``make()``."""
    if root is None:
        return make()
    folder = Path(root) / cache_key(params, digest or source_digest())
    if (folder / "meta.json").is_file():
        return load_scenes(folder)
    scenes = make()
    try:
        save_scenes(folder, scenes)
    except OSError as e:
        shutil.rmtree(folder.with_name(f"{folder.name}.tmp-{os.getpid()}"), ignore_errors=True)
        if not (folder / "meta.json").is_file():  # else another run stored the same list
            # a full disk costs the next start its time, never this run its scenes
            print(f"scene cache: could not store {folder} ({e}); the next start renders "
                  "again", flush=True)
    return scenes
