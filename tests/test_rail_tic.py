"""Tic rail backend through real pyusb on a fake backend (usb.backend.IBackend)."""

from __future__ import annotations

import errno

import pytest
import usb.core

from capture.rail import tic as T
from capture.rail.base import RailConfig, RailError
from capture.rail.factory import make_rail
from capture.rail.tic import TicRail, describe_errors, parse_variables, split32
from rig.errors import ConfigError
from tests.mocks.fake_usb import FakeTic, FakeUsbBackend


def cfg(**kw) -> RailConfig:
    base = dict(backend="tic", serial_number="00123456", steps_per_mm=80.0, speed_mm_s=1000.0,
                timeout_s=2.0, soft_limits_mm=[0.0, 300.0])
    base.update(kw)
    return RailConfig(**base)


def rail_with(*tics: FakeTic, **kw) -> TicRail:
    return TicRail(cfg(**kw), backend=FakeUsbBackend(list(tics)), poll_s=0.01)


def codes(tic: FakeTic) -> list[int]:
    return [c for c, _ in tic.commands]


def test_split32_and_parse_variables_round_trip():
    assert split32(-1) == (0xFFFF, 0xFFFF) and split32(0x12345678) == (0x5678, 0x1234)
    tic = FakeTic()
    tic.position, tic.target, tic.energized = -1234, 99, True
    v = parse_variables(tic.variables())
    assert (v.current_position, v.target_position, v.energized, v.position_uncertain) == (-1234, 99, True, True)
    assert "motor driver error" in describe_errors(0b10) and describe_errors(0) == "none"
    with pytest.raises(RailError, match="too short"):
        parse_variables(b"\x00" * 10)


def test_open_energizes_exits_safe_start_and_moves_in_steps():
    tic = FakeTic()
    rail = make_rail(cfg(), backend=FakeUsbBackend([tic]), poll_s=0.01)
    assert isinstance(rail, TicRail)
    with rail:
        c = codes(tic)
        assert c.index(T.CMD_ENERGIZE) < c.index(T.CMD_EXIT_SAFE_START)
        assert (T.CMD_SET_MAX_SPEED, 1000 * 80 * 10_000) in tic.commands
        assert not rail.position_known  # power-up: position uncertain
        x = rail.move_to(40.0)
        assert x == pytest.approx(40.0) and tic.position == 3200
        assert (T.CMD_SET_TARGET_POSITION, 3200) in tic.commands
        st = rail.status()
        assert st.state == "normal" and st.position_mm == pytest.approx(40.0) and st.backend == "tic"
    assert codes(tic)[-2:] == [T.CMD_HALT_AND_HOLD, T.CMD_DEENERGIZE]  # close makes it safe


def test_command_timeout_is_kept_reset_during_a_long_move():
    tic = FakeTic(command_timeout_s=0.08)
    tic.max_speed = 80 * 200 * 10_000  # 200 mm/s → 40 mm takes 0.2 s > the 0.08 s timeout
    with rail_with(tic, speed_mm_s=200.0) as rail:
        rail.move_to(40.0)
    assert codes(tic).count(T.CMD_RESET_COMMAND_TIMEOUT) >= 5
    assert not tic.errors_occurred & (1 << 6)


def test_home_makes_position_known():
    tic = FakeTic()
    with rail_with(tic) as rail:
        rail.home()
        assert rail.position_known and (T.CMD_GO_HOME, 0) in tic.commands


def test_never_reaching_target_times_out_halts_and_deenergizes():
    tic = FakeTic()
    tic.stall_at = 800
    with rail_with(tic, timeout_s=0.3) as rail:
        with pytest.raises(RailError, match=r"move to 40 mm not finished within 0.3 s.*halted"):
            rail.move_to(40.0)
        assert codes(tic)[-2:] == [T.CMD_HALT_AND_HOLD, T.CMD_DEENERGIZE]
        assert not tic.energized
        tic.stall_at = None  # jam cleared
        rail.move_to(5.0)  # the next move re-energizes
        assert tic.position == 400


def test_driver_error_mid_move_is_named():
    tic = FakeTic()
    tic.fault_at = (1600, 1 << 1)
    with rail_with(tic) as rail:
        with pytest.raises(RailError, match="motor driver error"):
            rail.move_to(40.0)


def test_unplug_mid_move_makes_position_unknown():
    tic = FakeTic()
    tic.unplug_at = 1600
    with rail_with(tic) as rail:
        with pytest.raises(RailError, match="disconnected"):
            rail.move_to(40.0)
        assert not rail.position_known


def test_not_found_wrong_serial_several_and_permission():
    with pytest.raises(RailError, match="no Pololu Tic found"):
        rail_with().open()
    with pytest.raises(RailError, match=r"serial number '00123456' not found; found \['999'\]"):
        rail_with(FakeTic(serial="999")).open()
    with pytest.raises(RailError, match="several Tics"):
        rail_with(FakeTic(serial="1"), FakeTic(serial="2", address=6), serial_number=None).open()
    locked = FakeTic()
    locked.open_errno = errno.EACCES
    with pytest.raises(RailError, match="permission denied: install systemd/99-rigd.rules"):
        rail_with(locked).open()


def test_no_libusb_backend_is_explained():
    def find(**kw):
        raise usb.core.NoBackendError("No backend available")

    with pytest.raises(RailError, match="libusb"):
        TicRail(cfg(), find=find).open()


def test_soft_limits_before_anything_is_sent():
    tic = FakeTic()
    with rail_with(tic, soft_limits_mm=[0.0, 50.0]) as rail:
        n = len(tic.commands)
        with pytest.raises(ConfigError, match="outside"):
            rail.move_to(60.0)
        assert len(tic.commands) == n
