"""`rigd devices` and `rigd rail …` through the real CLI entry point, on fake device trees, the
GRBL pty simulator and a fake pyusb backend — and on this machine, which has no devices."""

from __future__ import annotations

import argparse
import errno
import json
import os

import pytest

from capture.discovery import list_cameras, list_tics, query_formats
from rig.app.cli import main
from rig.app.commands import devices as devices_cmd
from rig.app.commands import rail as rail_cmd
from rig.errors import ConfigError
from tests.mocks.fake_usb import FakeTic, FakeUsbBackend
from tests.mocks.grbl_sim import GrblSim


def fake_tree(tmp_path):
    dev, sys = tmp_path / "dev", tmp_path / "sys"
    (dev / "v4l" / "by-id").mkdir(parents=True)
    (dev / "v4l" / "by-path").mkdir(parents=True)
    for n, name in ((0, "HD USB Camera"), (1, "HD USB Camera")):
        (dev / f"video{n}").write_bytes(b"")
        d = sys / "class" / "video4linux" / f"video{n}"
        d.mkdir(parents=True)
        (d / "name").write_text(name + "\n")
    os.symlink("../../video0", dev / "v4l" / "by-id" / "usb-HD_USB_Camera_SN0001-video-index0")
    os.symlink("../../video1", dev / "v4l" / "by-id" / "usb-HD_USB_Camera_SN0001-video-index1")
    (dev / "rigd").mkdir()
    os.symlink("../video0", dev / "rigd" / "cam-left")
    return str(dev), str(sys)


def test_list_cameras_reads_names_and_stable_links(tmp_path):
    dev, sys = fake_tree(tmp_path)
    cams = list_cameras(dev, sys, probe=True)
    assert [c.device for c in cams] == [f"{dev}/video0", f"{dev}/video1"]
    assert cams[0].name == "HD USB Camera"
    assert cams[0].by_id == [f"{dev}/v4l/by-id/usb-HD_USB_Camera_SN0001-video-index0"]
    # a plain file is not a V4L2 node: the ioctl fails and becomes a note, not a crash
    assert cams[0].is_capture is None and "cannot query formats" in cams[0].note
    with pytest.raises(OSError):
        query_formats(f"{dev}/video0")


def test_list_tics_with_fake_backend():
    tics, note = list_tics(backend=FakeUsbBackend([FakeTic(serial="00998877", product=0x00C9)]))
    assert note == "" and [(t.product, t.serial) for t in tics] == [("T249", "00998877")]


def test_devices_render_with_everything_and_with_nothing(tmp_path):
    dev, sys = fake_tree(tmp_path)
    found = devices_cmd.collect(probe=False, dev_root=dev, sys_root=sys,
                                usb_backend=FakeUsbBackend([FakeTic(serial="42")]))
    text = devices_cmd.render(found)
    assert "by-id: " + dev + "/v4l/by-id/usb-HD_USB_Camera_SN0001-video-index0" in text
    assert f"udev (systemd/99-rigd.rules): {dev}/rigd/cam-left" in text
    assert "Tic T834  serial 42" in text and "rail.serial_number" in text
    empty = devices_cmd.render({"cameras": [], "serial_ports": [], "tics": [], "tic_note": ""})
    assert "none found (no /dev/video* nodes)" in empty and "ttyUSB" in empty and "vendor 1ffb" in empty


def test_rigd_devices_on_this_machine(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "Cameras (V4L2):" in out and "Serial ports:" in out and "Tic controllers" in out
    assert main(["devices", "--json", "--no-probe"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) == {"cameras", "serial_ports", "tics", "tic_note"}


def rig_file(tmp_path, port: str, limits=(0.0, 100.0)) -> str:
    p = tmp_path / "rig.yaml"
    p.write_text(
        "kind: moving-eye\ncameras:\n  center:\n    source: /dev/video0\n"
        f"rail:\n  backend: grbl\n  port: {port}\n  speed_mm_s: 1000\n  timeout_s: 2\n"
        f"  soft_limits_mm: [{limits[0]}, {limits[1]}]\n  stops_mm: [0, 40, 80]\n"
    )
    return str(p)


def test_rail_move_and_status_through_the_cli(tmp_path, capsys):
    # banner_on_open: an Arduino that resets on open, so the default banner wait ends at once
    with GrblSim(banner_on_open=True) as sim:
        path = rig_file(tmp_path, sim.port)
        assert main(["rail", "move", "40", "--rig", path]) == 0
        out = capsys.readouterr().out
        assert "moved to 40.000 mm" in out and "Idle" in out and sim.x == pytest.approx(40.0)
        assert main(["rail", "status", "--rig", path]) == 0
        assert "position 40.000 mm" in capsys.readouterr().out


def test_rail_status_does_not_clear_an_alarm(tmp_path, capsys):
    with GrblSim(alarm_on_boot=True, banner_on_open=True) as sim:
        assert main(["rail", "status", "--port", sim.port]) == 0
        assert "Alarm" in capsys.readouterr().out
        assert "$X" not in sim.received and sim.moves == []
        assert main(["rail", "unlock", "--port", sim.port]) == 0
        assert "$X" in sim.received


def test_rail_errors_are_one_line(tmp_path, capsys):
    with GrblSim() as sim:
        path = rig_file(tmp_path, sim.port)
        assert main(["rail", "move", "150", "--rig", path]) == 2
        err = capsys.readouterr().err
        assert "outside rail.soft_limits_mm [0, 100]" in err and err.count("\n") == 1
        assert sim.opens == 0  # refused before the port was touched
    assert main(["rail", "status"]) == 2
    assert "no rail configured" in capsys.readouterr().err
    assert main(["rail", "status", "--port", "/dev/ttyNOPE9"]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["rail", "move", "--port", "/dev/ttyNOPE9"]) == 2
    assert "expected a target in mm" in capsys.readouterr().err


def test_rail_home_on_a_tic_through_run(capsys):
    tic = FakeTic(serial="7")
    args = argparse.Namespace(action="home", mm=None, rig=None, port=None, backend="tic",
                              serial_number="7")
    assert rail_cmd.run(args, backend=FakeUsbBackend([tic]), poll_s=0.01) == 0
    assert "position 0.000 mm (known)" in capsys.readouterr().out
    assert (0x97, 0) in tic.commands and not tic.energized  # homed, then left safe
    with pytest.raises(ConfigError, match="no alarm lock"):
        rail_cmd.run(argparse.Namespace(action="unlock", mm=None, rig=None, port=None,
                                        backend="tic", serial_number="7"),
                     backend=FakeUsbBackend([tic]), poll_s=0.01)


class FakeV4L2Driver:
    """Answers the V4L2 enumeration ioctls at the byte offsets of linux/videodev2.h (written out
    here independently of capture.discovery's struct formats, so a layout slip shows up)."""

    SIZES = {"MJPG": [(1280, 720), (1920, 1080), (640, 480)], "YUYV": [(640, 480)]}
    RATES = {"MJPG": [(1, 30), (1, 15)], "YUYV": [(1, 30)]}
    FORMATS = [("MJPG", b"Motion-JPEG"), ("YUYV", b"YUYV 4:2:2")]

    def __init__(self, capture: bool = True):
        self.capture = capture

    @staticmethod
    def code(fourcc: str) -> int:
        return int.from_bytes(fourcc.encode(), "little")

    def __call__(self, fd, request, buf, mutate=True):
        import struct as S

        def name_of(code):
            return code.to_bytes(4, "little").decode()

        if request == 0x80685600:  # VIDIOC_QUERYCAP, 104 bytes
            assert len(buf) == 104
            S.pack_into("<II", buf, 84, 0x84A00001, 0x04200001 if self.capture else 0x04A00000)
            return 0
        if request == 0xC0405602:  # VIDIOC_ENUM_FMT, 64 bytes
            assert len(buf) == 64
            index, typ = S.unpack_from("<II", buf, 0)
            if typ != 1 or index >= len(self.FORMATS):
                raise OSError(errno.EINVAL, "Invalid argument")
            fcc, desc = self.FORMATS[index]
            buf[12:44] = desc.ljust(32, b"\0")
            S.pack_into("<I", buf, 44, self.code(fcc))
            return 0
        if request == 0xC02C564A:  # VIDIOC_ENUM_FRAMESIZES, 44 bytes
            assert len(buf) == 44
            index, pix = S.unpack_from("<II", buf, 0)
            sizes = self.SIZES[name_of(pix)]
            if index >= len(sizes):
                raise OSError(errno.EINVAL, "Invalid argument")
            S.pack_into("<III", buf, 8, 1, *sizes[index])
            return 0
        if request == 0xC034564B:  # VIDIOC_ENUM_FRAMEINTERVALS, 52 bytes
            assert len(buf) == 52
            index, pix, w, h = S.unpack_from("<IIII", buf, 0)
            rates = self.RATES[name_of(pix)]
            if index >= len(rates):
                raise OSError(errno.EINVAL, "Invalid argument")
            S.pack_into("<III", buf, 16, 1, *rates[index])
            return 0
        raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")


def test_query_formats_decodes_the_kernel_structs(tmp_path, monkeypatch):
    import capture.discovery as disc

    node = tmp_path / "video0"
    node.write_bytes(b"")
    monkeypatch.setattr(disc.fcntl, "ioctl", FakeV4L2Driver())
    is_capture, formats = query_formats(str(node))
    assert is_capture
    assert [(f.fourcc, f.description) for f in formats] == [("MJPG", "Motion-JPEG"), ("YUYV", "YUYV 4:2:2")]
    assert formats[0].sizes[0] == (1920, 1080, [30.0, 15.0])  # largest first
    assert [s[:2] for s in formats[0].sizes] == [(1920, 1080), (1280, 720), (640, 480)]
    line = devices_cmd._format_line(formats[0])
    assert line.startswith("MJPG (Motion-JPEG): 1920x1080@30/15, 1280x720@30/15")
    monkeypatch.setattr(disc.fcntl, "ioctl", FakeV4L2Driver(capture=False))
    assert query_formats(str(node)) == (False, [])  # the metadata node of a UVC camera
