"""Per-thread CPU accounting (rig/cputime.py), the live view's rest (online/liveview.py) and the
--data source's gate (rig/app/datafeed.py): the pieces that keep a --data run's CPU on training
and say where it went."""

from __future__ import annotations

import threading
import time

import pytest

from online.liveview import rest_after
from rig.app.datafeed import DataFeed
from rig.cputime import TASKS, CpuLedger, shares, thread_cpu_s
from tests.waiting import HANG_S, wait_until

linux = pytest.mark.skipif(not TASKS.is_dir(), reason="per-thread CPU times need /proc")


@linux
def test_a_busy_thread_is_counted_in_its_group_and_kept_after_it_ends():
    ledger = CpuLedger({"burner": "work", "burner-idle": "idle"}, pool_group="pools")
    burned, go = threading.Event(), threading.Event()

    def burn() -> None:
        while time.thread_time() < 0.1:  # this thread's own CPU time, not the clock
            pass
        burned.set()
        go.wait(HANG_S)

    t = threading.Thread(target=burn, name="burner-1")
    t.start()
    assert burned.wait(HANG_S)
    alive = ledger.sample()
    go.set()
    t.join(HANG_S)
    ended = ledger.sample()
    assert set(alive) == {"work", "idle", "pools", "other"}
    assert alive["work"] >= 0.08 and alive["idle"] == 0.0  # the longest matching prefix wins
    assert ended["work"] >= alive["work"]  # a thread's time outlives the thread
    # the kernel drops the thread from /proc a moment after Python's join returns (the test
    # below): on a busy machine that moment is long, so wait for it
    assert thread_cpu_s() is not None
    assert wait_until(lambda: t.native_id not in thread_cpu_s())
    assert ledger.sample()["work"] >= ended["work"]  # and its time is still counted


def test_a_joined_thread_still_listed_by_the_os_keeps_its_group(monkeypatch):
    """Python's join returns before the kernel drops the thread: /proc may list it once more,
    with no Python name. Its time stays in its group (it went to the pools group, and the
    group it worked for read 0)."""
    import rig.cputime as cputime

    t = threading.Thread(target=lambda: None, name="burner-1")
    t.start()
    t.join(HANG_S)
    times = {t.native_id: 0.0}
    monkeypatch.setattr(cputime, "thread_cpu_s", lambda: dict(times))
    ledger = CpuLedger({"burner": "work"}, pool_group="pools")
    names = {t.native_id: t}  # the thread as Python listed it while it ran
    monkeypatch.setattr(cputime.threading, "enumerate", lambda: list(names.values()))
    times[t.native_id] = 0.3
    assert ledger.sample()["work"] == pytest.approx(0.3)
    names.clear()  # joined: Python no longer lists it, /proc still does
    times[t.native_id] = 0.5
    after = ledger.sample()
    assert after["work"] == pytest.approx(0.5) and after["pools"] == 0.0
    # a thread Python never started (a worker pool's) is in the pools group from the start
    times[12345678] = 0.2
    assert ledger.sample()["pools"] == pytest.approx(0.2)


def test_shares_are_fractions_of_the_time_spent_between_samples():
    before = {"training": 10.0, "labels": 5.0, "other": 1.0}
    now = {"training": 19.0, "labels": 5.5, "other": 1.5}
    s = shares(now, before)
    assert s == pytest.approx({"training": 0.9, "labels": 0.05, "other": 0.05})
    assert shares(before, before) == {"training": 0.0, "labels": 0.0, "other": 0.0}


def test_the_live_view_rests_so_that_frames_take_at_most_their_share():
    assert rest_after(0.3, 0.1) == pytest.approx(2.7)  # 0.3 / (0.3 + 2.7) = 10 %
    assert rest_after(0.3, 1.0) == 0.0 and rest_after(0.3, None) == 0.0


def test_the_data_gate_reads_one_scene_at_a_time_then_one_per_refill_period():
    state = {"in_flight": 1, "full": False, "steps": 0}
    feed = DataFeed(full=lambda: state["full"], steps=lambda: state["steps"], refill_every=3)
    feed.attach(lambda: state["in_flight"])
    assert not feed(0.0)  # a scene still on its way to the buffer
    state["in_flight"] = 0
    assert feed(0.0)  # room in the buffer: read
    state["full"] = True
    assert not feed(0.0)  # full: training goes first
    state["steps"] = 2
    assert not feed(0.0)
    state["steps"] = 3
    assert feed(0.0) and feed.refills == 1
    assert not feed(0.0)  # the next one 3 steps later
    state["steps"] = 6
    assert feed(0.0) and feed.refills == 2
