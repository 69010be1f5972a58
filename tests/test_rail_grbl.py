"""GRBL rail backend against the simulator through real pyserial: an in-process ``grblsim://``
port for the protocol, and one real pseudo-terminal for the real-port path."""

from __future__ import annotations

import errno
import re
import threading

import pytest
import serial

from capture.rail.base import RailConfig, RailError, RailLocked
from capture.rail.grbl import GrblRail, describe_alarm, describe_error, parse_status
from rig.errors import ConfigError
from tests.mocks.grbl_sim import GrblSim
from tests.waiting import wait_until


def cfg_for(port: str, **kw) -> RailConfig:
    base = dict(backend="grbl", port=port, speed_mm_s=400.0, timeout_s=2.0,
                soft_limits_mm=[0.0, 300.0], stops_mm=[0.0, 40.0, 80.0])
    base.update(kw)
    return RailConfig(**base)


def rail_for(sim: GrblSim, **kw) -> GrblRail:
    return GrblRail(cfg_for(sim.port, **kw), banner_timeout_s=0.2, reply_timeout_s=0.3, poll_s=0.01)


@pytest.fixture
def sim():
    s = GrblSim()
    yield s
    s.close()


def test_parse_status_and_tables():
    st = parse_status("<Run|MPos:12.500,0.000,0.000|FS:1200,0|WCO:2.000,0.000,0.000>")
    assert st["state"] == "Run" and st["mpos"][0] == 12.5 and st["wco"][0] == 2.0
    with pytest.raises(ValueError):
        parse_status("<|MPos:1,2,3>")
    assert "homing is not enabled" in describe_error(5)
    assert "position lost" in describe_alarm(1) and "rigd rail home" in describe_alarm(3)
    assert "unknown" in describe_error(99)


def test_silent_board_gets_soft_reset_then_moves_and_waits_for_idle(sim):
    with rail_for(sim) as rail:
        assert sim.resets == 1  # no banner on open → Ctrl-X → banner
        assert not rail.position_known  # fresh controller: not homed
        x = rail.move_to(40.0)
        assert x == pytest.approx(40.0, abs=1e-3) and sim.x == pytest.approx(40.0)
        assert sim.received[-1] == "G1 X40.000 F24000.0"
        assert "G21 G90" in sim.received
        # it polled with '?' while the carriage moved and saw it move
        assert sim.realtime.count(b"?") >= 3
        st = rail.status()
        assert st.state == "Idle" and st.position_mm == pytest.approx(40.0)
        rail.move_to(0.0)
        assert sim.x == 0.0


def test_banner_on_open_needs_no_reset_and_garbage_before_it_is_ignored():
    with GrblSim(banner_on_open=True, boot_noise=b"\x00\xf0\x8c junk\r\nok\r\n") as sim:
        # the in-process port boots the board the moment it is opened: no timing to race
        rail = GrblRail(cfg_for(sim.port), banner_timeout_s=30.0, reply_timeout_s=0.3, poll_s=0.01)
        with rail:
            assert sim.resets == 0 and rail.banner.startswith("Grbl 1.1")
            # the stray 'ok' before the banner was not taken as the answer to a command
            assert rail.move_to(5.0) == pytest.approx(5.0)


def test_work_coordinates_from_wco():
    with GrblSim(wco_x=10.0) as sim, rail_for(sim) as rail:
        x = rail.move_to(20.0)
        assert x == pytest.approx(20.0) and sim.x == pytest.approx(30.0)  # MPos − WCO


def test_soft_limits_checked_before_sending(sim):
    with rail_for(sim, soft_limits_mm=[0.0, 100.0]) as rail:
        with pytest.raises(ConfigError, match=r"outside rail.soft_limits_mm \[0, 100\]"):
            rail.move_to(150.0)
        with pytest.raises(ConfigError, match="expected a number"):
            rail.move_to(float("nan"))
    assert sim.moves == []


def test_alarm_on_boot_is_never_unlocked_behind_the_users_back():
    with GrblSim(alarm_on_boot=True) as sim, rail_for(sim) as rail:
        assert "$X" not in sim.received and not rail.position_known
        with pytest.raises(RailLocked, match=r"home the rail \(`rigd rail home`\) or unlock it "
                                             r"\(`rigd rail unlock`\) if you know where it is"):
            rail.move_to(10.0)
        assert sim.moves == []
        rail.unlock()  # the user's explicit choice
        rail.move_to(10.0)
        assert sim.moves


def test_rail_move_on_a_rail_in_alarm_refuses_in_one_line(capsys):
    from rig.app.cli import main

    with GrblSim(alarm_on_boot=True) as sim:
        assert main(["rail", "move", "20", "--port", sim.port]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "if you know where it is" in err, err
        assert "$X" not in sim.received and sim.moves == []


def test_alarm_on_boot_is_unlocked_when_the_rig_file_opts_in():
    with GrblSim(alarm_on_boot=True) as sim, rail_for(sim, unlock_on_start=True) as rail:
        assert "$X" in sim.received and sim.state == "Idle"
        assert not rail.position_known
        rail.move_to(10.0)


def test_home_on_start_homes_and_knows_position():
    with GrblSim(alarm_on_boot=True, homing_enabled=True) as sim:
        with rail_for(sim, home_on_start=True) as rail:
            assert "$H" in sim.received and rail.position_known
            assert rail.status().position_known


def test_home_without_homing_is_error5_with_fix(sim):
    with rail_for(sim) as rail:
        with pytest.raises(RailError, match=r"error:5 \(homing is not enabled"):
            rail.home()
        assert not rail.position_known


def test_alarm_mid_move_raises_and_position_becomes_unknown():
    with GrblSim(homing_enabled=True) as sim:
        with rail_for(sim, home_on_start=True) as rail:
            assert rail.position_known
            sim.alarm_mid_move = 1
            with pytest.raises(RailError, match=r"ALARM:1 \(hard limit"):
                rail.move_to(80.0)
            assert not rail.position_known
            with pytest.raises(RailError, match="controller in ALARM:1"):
                rail.move_to(10.0)  # locked until homed/unlocked, and nothing sent
            n = len(sim.moves)
            rail.home()
            assert rail.position_known and len(sim.moves) == n
            rail.move_to(10.0)


def test_never_idle_times_out_and_halts_the_rail(sim):
    sim.stall_at_mm = 20.0
    with rail_for(sim, timeout_s=0.4) as rail:
        with pytest.raises(RailError, match=r"did not reach 40 mm within 0.4 s.*halted"):
            rail.move_to(40.0)
        # feed hold first, then the soft reset that flushes the planner
        assert b"!" in sim.realtime and b"\x18" in sim.realtime[sim.realtime.index(b"!"):]
        assert sim.state == "Idle" and sim.x == pytest.approx(20.0)  # held, then reset
        assert sim.target == sim.x  # planner flushed: it will not resume on its own


def test_error_answer_names_meaning(sim):
    with rail_for(sim) as rail:
        with pytest.raises(RailError, match=r"'G5' refused: error:20"):
            rail.command("G5")
        rail.move_to(1.0)  # the link is still usable


def test_garbage_replies_time_out_with_baud_hint(sim):
    with rail_for(sim) as rail:
        sim.garbage_replies = True
        with pytest.raises(RailError, match=r"no reply to 'G21 G90' for 0.3 s: got b'\\x80\\x81ok\?"
                                             r"\\x00ga…' \(not GRBL: wrong baud rate"):
            rail.command("G21 G90")
        assert rail.garbage_lines >= 1


def test_a_peer_that_is_not_grbl_is_named_with_what_it_sent():
    with GrblSim() as sim:
        sim.not_grbl = b"\x8f\x13\xa2\x07\xee\x01\x9c\x55\x10"  # a few bytes, no end of line
        rail = rail_for(sim)
        with pytest.raises(RailError) as e:
            rail.open()
        msg = str(e.value)
        assert "no GRBL banner" in msg and "silent" not in msg, msg
        assert "got b'\\x8f\\x13\\xa2\\x07\\xee\\x01\\x9cU…' (not GRBL: " in msg, msg
        assert "\n" not in msg and rail._ser is None


def test_a_controller_that_freezes_while_idle_says_what_was_seen_and_that_position_is_lost(sim):
    with GrblSim(homing_enabled=True) as sim, rail_for(sim, home_on_start=True) as rail:
        rail.move_to(10.0)
        assert rail.position_known
        sim.frozen = True
        with pytest.raises(RailError) as e:
            rail.status()
        msg = str(e.value)
        assert re.search(r"no reply to '\?' for 0.3 s after \d+ ok's and \d+ status report", msg), msg
        assert "the rail position is now unknown: home it (`rigd rail home`) before the next move" in msg
        assert "silent" not in msg and "\n" not in msg
        assert not rail.position_known


def test_a_controller_that_freezes_mid_move_fails_the_move_in_one_line(capsys):
    from rig.app.cli import main

    with GrblSim() as sim:
        sim.freeze_mid_move = True
        assert main(["rail", "move", "200", "--port", sim.port]) == 2
        err = capsys.readouterr().err
        # the not-homed warning before the move, then the one error line
        lines = err.splitlines()
        assert "not referenced" in lines[0] and len(lines) == 2 and "Traceback" not in err, err
        assert re.search(r"no reply to '\?' for \d+.\d s after [1-9]\d* ok's", lines[1]), err
        assert "home it (`rigd rail home`) before the next move" in err, err
        assert 0 < sim.x < 200.0  # stopped where it froze


def test_silent_controller_is_a_clear_error():
    with GrblSim() as sim:
        sim.silent = True
        rail = rail_for(sim)
        with pytest.raises(RailError, match="no GRBL banner.*silent"):
            rail.open()
        assert rail._ser is None  # closed again


def test_disconnect_mid_move_fails_the_move(sim):
    with rail_for(sim) as rail:
        sim.disconnect_mid_move = True
        with pytest.raises(RailError, match="serial connection lost.*unknown"):
            rail.move_to(80.0)
        assert not rail.position_known
        rail.stop()  # a dead link: no exception


def _assert_busy_while_held(port: str) -> None:
    holder = serial.serial_for_url(port, exclusive=True)
    try:
        with pytest.raises(RailError, match="busy"):
            GrblRail(cfg_for(port)).open()
    finally:
        holder.close()


def test_real_pty_port_opens_moves_and_is_locked_exclusively():
    """The real-port path (termios, the kernel's exclusive lock) on a pseudo-terminal."""
    with GrblSim(pty=True) as sim:
        assert sim.port.startswith("/dev/")
        with rail_for(sim) as rail:  # no banner on open: found by a soft reset
            assert rail.move_to(10.0) == pytest.approx(10.0) and sim.x == pytest.approx(10.0)
        _assert_busy_while_held(sim.port)


def test_port_missing_busy_or_forbidden(sim):
    with pytest.raises(RailError, match="not found.*rigd devices"):
        GrblRail(cfg_for("/dev/ttyNOPE0")).open()
    with pytest.raises(RailError, match="not found"):
        GrblRail(cfg_for("grblsim://nobody")).open()
    _assert_busy_while_held(sim.port)

    def forbidden(port, **kw):  # tests run as root, so EACCES comes through the seam
        raise serial.SerialException(errno.EACCES, f"could not open port {port}: [Errno 13] Permission denied")

    with pytest.raises(RailError, match="dialout"):
        GrblRail(cfg_for(sim.port), serial_factory=forbidden).open()
    with pytest.raises(ConfigError, match="rail.port"):
        GrblRail(cfg_for("")).open()


def test_one_command_in_flight(sim):
    with rail_for(sim) as rail:
        errors = []

        def spam():
            try:
                for _ in range(20):
                    rail.command("G90")
            except Exception as e:  # pragma: no cover - would be the failure
                errors.append(e)

        threads = [threading.Thread(target=spam) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=10)
        assert errors == [] and sim.received.count("G90") == 60


def test_close_from_another_thread_unblocks_a_move(sim):
    sim.stall_at_mm = 10.0
    rail = GrblRail(cfg_for(sim.port, timeout_s=30.0), banner_timeout_s=0.2, reply_timeout_s=5.0, poll_s=0.01)
    rail.open()
    caught: list[Exception] = []

    def move():
        try:
            rail.move_to(40.0)
        except Exception as e:
            caught.append(e)

    t = threading.Thread(target=move)
    t.start()
    assert wait_until(lambda: sim.x >= 10.0), "the carriage never reached the jam"
    rail.close()
    t.join(timeout=2.0)  # far below the 30 s move timeout and the 5 s reply timeout
    assert not t.is_alive() and len(caught) == 1 and isinstance(caught[0], RailError)
    assert "closed" in str(caught[0])


def test_controller_settings_that_disagree_with_the_config_are_named(caplog):
    import logging

    with GrblSim(steps_per_mm=100.0, max_travel=200.0) as sim:
        with caplog.at_level(logging.WARNING), rail_for(sim) as rail:
            assert rail.settings[100] == 100.0
    assert "$100=100 steps/mm but rail.steps_per_mm is 80" in caplog.text
    assert "exceeds the controller travel $130=200" in caplog.text
