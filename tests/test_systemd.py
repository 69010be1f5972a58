"""systemd units: `systemd-analyze verify` accepts them and `systemd-analyze security` rates each
in the "OK" band (exposure ≤ 4.0) while they can still open cameras and the rail."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
UNITS = ["rigd-finetune.service", "rigd-capture.service"]
ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def _unit_with_real_binary(tmp_path: Path, name: str) -> Path:
    """The unit as shipped, with ExecStart's /usr/local/bin/rigd pointed at an executable that
    exists here (verify fails on a missing binary, which is the point of the check)."""
    stub = tmp_path / "rigd"
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    text = (REPO / "systemd" / name).read_text()
    assert "ExecStart=/usr/local/bin/rigd " in text
    out = tmp_path / name
    out.write_text(text.replace("/usr/local/bin/rigd", str(stub)))
    return out


def _directives(name: str) -> dict[str, list[str]]:
    d: dict[str, list[str]] = {}
    for line in (REPO / "systemd" / name).read_text().splitlines():
        if "=" in line and not line.lstrip().startswith(("#", "[")):
            k, v = line.split("=", 1)
            d.setdefault(k.strip(), []).append(v.strip())
    return d


@pytest.mark.parametrize("name", UNITS)
def test_verify_accepts_the_unit(tmp_path, name):
    unit = _unit_with_real_binary(tmp_path, name)
    r = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "Unknown key" not in r.stderr and "Unknown section" not in r.stderr, r.stderr


def test_verify_catches_a_broken_unit(tmp_path):
    """The check can fail: a missing binary and a bad Type= are refused."""
    unit = tmp_path / "broken.service"
    text = (REPO / "systemd" / UNITS[0]).read_text().replace("Type=notify", "Type=notifyy")
    unit.write_text(text.replace("/usr/local/bin/rigd", str(tmp_path / "missing")))
    r = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


@pytest.mark.parametrize("name", UNITS)
def test_security_exposure_is_ok(tmp_path, name):
    unit = _unit_with_real_binary(tmp_path, name)
    r = subprocess.run([ANALYZE, "security", "--offline=yes", str(unit)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+) (\w+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    assert float(m.group(1)) <= 4.0, m.group(0)


@pytest.mark.parametrize("name", UNITS)
def test_unit_is_a_notify_daemon_that_can_still_reach_the_rig(name):
    d = _directives(name)
    assert d["Type"] == ["notify"] and d["Restart"] == ["on-failure"]
    assert int(d["WatchdogSec"][0]) > 0 and int(d["TimeoutStopSec"][0]) > 10  # rigd stops in 10 s
    assert d["User"] == ["rigd"] and set(d["SupplementaryGroups"][0].split()) >= {"video", "dialout"}
    assert d["ProtectSystem"] == ["strict"] and "rigd" in d["StateDirectory"][0].split()
    assert d["DevicePolicy"] == ["closed"]
    allowed = {v.split()[0] for v in d["DeviceAllow"]}
    assert allowed >= {"char-video4linux", "char-ttyUSB", "char-ttyACM", "char-usb_device"}
    assert "PrivateDevices" not in d or d["PrivateDevices"] == ["no"]  # would hide /dev/video*
    assert "PrivateUsers" not in d  # would map the video/dialout groups away
    assert "%S/rigd" in d["ExecStart"][0]  # checkpoints/recordings in the state directory


def test_udev_rules_name_cameras_and_rail_for_the_service_groups():
    rules = (REPO / "systemd" / "99-rigd.rules").read_text()
    lines = [ln for ln in rules.splitlines() if ln.strip() and not ln.startswith("#")]
    for ln in lines:
        assert re.search(r'SYMLINK\+="rigd/[\w-]+"', ln) and 'MODE="0660"' in ln, ln
    cams = [ln for ln in lines if 'SUBSYSTEM=="video4linux"' in ln]
    assert len(cams) == 3 and all('GROUP="video"' in ln and 'ATTR{index}=="0"' in ln for ln in cams)
    rails = [ln for ln in lines if 'SUBSYSTEM=="tty"' in ln or 'SUBSYSTEM=="usb"' in ln]
    assert rails and all('GROUP="dialout"' in ln for ln in rails)
    assert any('ATTR{idVendor}=="1ffb"' in ln for ln in rails)  # Pololu Tic


@pytest.mark.parametrize("name", UNITS)
def test_exec_start_is_a_valid_unbounded_rigd_command(name):
    """ExecStart parses with rigd's own parser, and the capture service runs --forever (not a
    year-long --duration)."""
    import shlex

    from rig.app.cli import build_parser

    argv = shlex.split(_directives(name)["ExecStart"][0])[1:]
    args = build_parser(argv[0]).parse_args(argv)
    if argv[0] == "capture":
        assert args.forever and args.duration is None and args.scenes is None
    if argv[0] == "finetune":
        assert args.steps is None and args.duration is None
