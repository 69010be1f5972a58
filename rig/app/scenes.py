"""Scene folders as the commands read them: every scene checked once, bad ones skipped with one
counted warning each (``eval --data``, ``train --data``; ``finetune --data`` skips in
:class:`capture.scene_source.SceneDirSource`)."""

from __future__ import annotations

import logging

from capture.recorder import find_scenes, screen_scenes
from rig.errors import DataError

log = logging.getLogger("rigd.app.scenes")


def good_scenes(roots) -> tuple[list, int]:
    """(the readable scene folders under ``roots``, how many bad ones were skipped). None
    readable → DataError."""
    roots = [roots] if isinstance(roots, str) else list(roots)
    paths = [p for r in roots for p in find_scenes(r)]
    good, bad = screen_scenes(paths)
    if not good and len(bad) == 1:
        raise DataError(bad[0][1])  # the one scene there: its own message is the whole story
    for i, (_, why) in enumerate(bad, 1):
        log.warning("skipping bad scene %d of %d: %s", i, len(paths), why)
    if not good:
        what = (f"all {len(bad)} scene(s) are bad (see the warnings)" if bad
                else "expected recorded scenes, found none")
        raise DataError(f"--data {[str(r) for r in roots]}: {what}; record some with "
                        "`rigd capture` or point at a folder of scenes")
    if bad:
        log.warning("%d bad scene(s) skipped, %d used", len(bad), len(good))
    return good, len(bad)
