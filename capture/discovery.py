"""What is plugged in: V4L2 cameras (with formats and sizes), serial ports, Pololu Tic controllers.

Used by ``rigd devices`` for bring-up. Every probe degrades to a note instead of failing: a
machine with no devices, no permissions or no libusb still gets a useful answer. The roots
(``/dev``, ``/sys``) are parameters so tests can hand in a fake tree.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# ---- V4L2 ioctls (linux/videodev2.h; sizes are those of the x86-64/arm64 ABI) -------------
V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_DEVICE_CAPS = 0x80000000
V4L2_BUF_TYPE_VIDEO_CAPTURE = 1
V4L2_FRMSIZE_TYPE_DISCRETE = 1
V4L2_FRMIVAL_TYPE_DISCRETE = 1

_CAP_FMT = "16s32s32sIII3I"  # struct v4l2_capability (104 bytes)
_FMTDESC_FMT = "III32sII3I"  # struct v4l2_fmtdesc (64 bytes)
_FRMSIZE_FMT = "III6I2I"  # struct v4l2_frmsizeenum (44 bytes)
_FRMIVAL_FMT = "IIIII6I2I"  # struct v4l2_frmivalenum (52 bytes)


def _iowr(nr: int, size: int, read_only: bool = False) -> int:
    direction = 2 if read_only else 3  # _IOR / _IOWR
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


VIDIOC_QUERYCAP = _iowr(0, struct.calcsize(_CAP_FMT), read_only=True)
VIDIOC_ENUM_FMT = _iowr(2, struct.calcsize(_FMTDESC_FMT))
VIDIOC_ENUM_FRAMESIZES = _iowr(74, struct.calcsize(_FRMSIZE_FMT))
VIDIOC_ENUM_FRAMEINTERVALS = _iowr(75, struct.calcsize(_FRMIVAL_FMT))


def fourcc_str(code: int) -> str:
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip()


@dataclass
class FormatInfo:
    """One pixel format: fourcc, description, and (width, height, [fps …]) per discrete size."""

    fourcc: str
    description: str
    sizes: list[tuple[int, int, list[float]]] = field(default_factory=list)


@dataclass
class CameraInfo:
    device: str
    name: str = ""
    by_id: list[str] = field(default_factory=list)
    by_path: list[str] = field(default_factory=list)
    rigd: list[str] = field(default_factory=list)  # /dev/rigd/* links of systemd/99-rigd.rules
    is_capture: bool | None = None  # None: could not ask (permissions, not a V4L2 node)
    formats: list[FormatInfo] = field(default_factory=list)
    note: str = ""


@dataclass
class SerialInfo:
    device: str
    by_id: list[str] = field(default_factory=list)
    rigd: list[str] = field(default_factory=list)
    description: str = ""
    hwid: str = ""


@dataclass
class TicInfo:
    product: str
    serial: str
    bus: int | None = None
    address: int | None = None
    note: str = ""


def _ioctl(fd: int, request: int, fmt: str, *values: Any) -> tuple:
    buf = bytearray(struct.pack(fmt, *values))
    fcntl.ioctl(fd, request, buf, True)
    return struct.unpack(fmt, bytes(buf))


def query_formats(path: str, max_sizes: int = 12) -> tuple[bool, list[FormatInfo]]:
    """(is a video-capture node, formats) of a V4L2 device via ioctls. Raises OSError."""
    fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
    try:
        cap = _ioctl(fd, VIDIOC_QUERYCAP, _CAP_FMT, b"", b"", b"", 0, 0, 0, 0, 0, 0)
        caps, device_caps = cap[4], cap[5]
        effective = device_caps if caps & V4L2_CAP_DEVICE_CAPS else caps
        if not effective & V4L2_CAP_VIDEO_CAPTURE:
            return False, []  # e.g. the metadata node every UVC camera also has
        formats = []
        for index in range(64):
            try:
                f = _ioctl(fd, VIDIOC_ENUM_FMT, _FMTDESC_FMT, index, V4L2_BUF_TYPE_VIDEO_CAPTURE,
                           0, b"", 0, 0, 0, 0, 0)
            except OSError as e:
                if e.errno == errno.EINVAL:
                    break  # end of the list
                raise
            pixfmt = f[4]
            info = FormatInfo(fourcc_str(pixfmt), f[3].split(b"\0", 1)[0].decode("ascii", "replace"))
            for si in range(256):
                try:
                    s = _ioctl(fd, VIDIOC_ENUM_FRAMESIZES, _FRMSIZE_FMT, si, pixfmt, 0, *([0] * 8))
                except OSError:
                    break
                if s[2] != V4L2_FRMSIZE_TYPE_DISCRETE:
                    info.sizes.append((s[4], s[7], []))  # stepwise: report the maximum
                    break
                w, h = s[3], s[4]
                fps = []
                for ii in range(32):
                    try:
                        iv = _ioctl(fd, VIDIOC_ENUM_FRAMEINTERVALS, _FRMIVAL_FMT, ii, pixfmt, w, h, 0, *([0] * 8))
                    except OSError:
                        break
                    if iv[4] != V4L2_FRMIVAL_TYPE_DISCRETE:
                        break
                    num, den = iv[5], iv[6]
                    if num:
                        fps.append(round(den / num, 2))
                info.sizes.append((w, h, fps))
            info.sizes.sort(key=lambda t: -t[0] * t[1])
            info.sizes = info.sizes[:max_sizes]
            formats.append(info)
        return True, formats
    finally:
        os.close(fd)


def _links_to(folder: Path, target: Path) -> list[str]:
    try:
        real = target.resolve()
        return sorted(str(p) for p in folder.iterdir() if p.resolve() == real)
    except OSError:
        return []


def list_cameras(dev_root: str = "/dev", sys_root: str = "/sys", probe: bool = True) -> list[CameraInfo]:
    """Every /dev/videoN with its sysfs name, stable links and (if ``probe``) formats."""
    dev, sysfs = Path(dev_root), Path(sys_root)
    nodes = sorted(dev.glob("video*"), key=lambda p: int(re.sub(r"\D", "", p.name) or 0))
    out = []
    for node in nodes:
        if not re.fullmatch(r"video\d+", node.name):
            continue
        info = CameraInfo(device=str(node))
        try:
            info.name = (sysfs / "class" / "video4linux" / node.name / "name").read_text().strip()
        except OSError:
            pass
        info.by_id = _links_to(dev / "v4l" / "by-id", node)
        info.by_path = _links_to(dev / "v4l" / "by-path", node)
        info.rigd = _links_to(dev / "rigd", node)
        if probe:
            try:
                info.is_capture, info.formats = query_formats(str(node))
            except OSError as e:
                if e.errno == errno.EACCES:
                    info.note = "permission denied: add the user to the video group"
                elif e.errno == errno.EBUSY:
                    info.note = "busy (another program streams from it)"
                else:
                    info.note = f"cannot query formats ({os.strerror(e.errno or 0) or e})"
        out.append(info)
    return out


def list_serial_ports(dev_root: str = "/dev") -> list[SerialInfo]:
    """Serial ports pyserial knows, with their /dev/serial/by-id links."""
    from serial.tools import list_ports

    by_id = Path(dev_root) / "serial" / "by-id"
    rigd = Path(dev_root) / "rigd"
    out = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        dev = Path(p.device)
        out.append(SerialInfo(p.device, _links_to(by_id, dev), _links_to(rigd, dev),
                              p.description or "", p.hwid or ""))
    return out


def list_tics(backend: Any = None, find: Any = None) -> tuple[list[TicInfo], str]:
    """(Tic controllers on USB, a note when listing was impossible)."""
    import usb.core

    from capture.rail.tic import TIC_PRODUCTS, TIC_VENDOR

    find = find or usb.core.find
    try:
        devices = list(find(find_all=True, idVendor=TIC_VENDOR, backend=backend))
    except usb.core.NoBackendError:
        return [], "pyusb has no USB backend (libusb-1.0 missing): install libusb-1.0-0 to list Tics"
    except usb.core.USBError as e:
        return [], f"USB enumeration failed: {e}"
    out = []
    for d in devices:
        if d.idProduct not in TIC_PRODUCTS:
            continue
        info = TicInfo(TIC_PRODUCTS[d.idProduct], "?", d.bus, d.address)
        try:
            info.serial = str(d.serial_number)
        except (usb.core.USBError, ValueError):
            info.note = "serial number unreadable: permission denied? install systemd/99-rigd.rules (dialout group)"
        out.append(info)
    return out, ""
