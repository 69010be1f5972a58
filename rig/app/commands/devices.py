"""``rigd devices``: list the cameras, serial ports and Tic controllers that are plugged in."""

from __future__ import annotations

import argparse
import dataclasses
import json

from capture import discovery


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "devices",
        help="list V4L2 cameras (formats, by-id paths), serial ports and Tic controllers",
        description="List what is plugged in, with the stable names to put in a rig file.",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--no-probe", action="store_true", help="do not open cameras to list their formats")
    p.set_defaults(func=run)


def _format_line(f: discovery.FormatInfo) -> str:
    sizes = []
    for w, h, fps in f.sizes:
        rate = "/".join(f"{r:g}" for r in sorted(set(fps), reverse=True)[:3])
        sizes.append(f"{w}x{h}" + (f"@{rate}" if rate else ""))
    return f"{f.fourcc} ({f.description}): {', '.join(sizes) or 'no sizes reported'}"


def collect(probe: bool = True, dev_root: str = "/dev", sys_root: str = "/sys",
            usb_backend=None) -> dict:
    cams = discovery.list_cameras(dev_root, sys_root, probe=probe)
    ports = discovery.list_serial_ports(dev_root)
    tics, tic_note = discovery.list_tics(backend=usb_backend)
    return {"cameras": cams, "serial_ports": ports, "tics": tics, "tic_note": tic_note}


def render(found: dict) -> str:
    lines = ["Cameras (V4L2):"]
    cams = found["cameras"]
    if not cams:
        lines += ["  none found (no /dev/video* nodes).",
                  "  Plug a UVC camera in and check `dmesg | tail`; in a container pass the device "
                  "through (e.g. --device /dev/video0)."]
    for c in cams:
        if c.is_capture is False:
            lines.append(f"  {c.device}  {c.name}  (metadata node, not a camera stream: skip)")
            continue
        lines.append(f"  {c.device}  {c.name or '(no name)'}")
        for link in c.rigd:
            lines.append(f"    udev (systemd/99-rigd.rules): {link}")
        for link in c.by_id:
            lines.append(f"    by-id: {link}   <- use this as cameras.<view>.source")
        if not c.by_id:
            lines.append("    no /dev/v4l/by-id link (udev not running?): roles may swap after re-plug")
        for f in c.formats:
            lines.append(f"    {_format_line(f)}")
        if c.note:
            lines.append(f"    note: {c.note}")
    lines.append("Serial ports:")
    ports = found["serial_ports"]
    if not ports:
        lines.append("  none found. A GRBL board appears as /dev/ttyUSB* or /dev/ttyACM* "
                     "(and /dev/serial/by-id/...): check the cable and `dmesg | tail`.")
    for p in ports:
        desc = "" if p.description in ("", "n/a") else f"  {p.description}"
        lines.append(f"  {p.device}{desc}" + ("  (built-in UART)" if p.hwid in ("", "n/a") else f"  [{p.hwid}]"))
        for link in p.rigd + p.by_id:
            lines.append(f"    {link}   <- use this as rail.port")
    lines.append("Tic controllers (USB):")
    if found["tic_note"]:
        lines.append(f"  {found['tic_note']}")
    elif not found["tics"]:
        lines.append("  none found (USB vendor 1ffb). Check the cable and that the Tic has power.")
    for t in found["tics"]:
        lines.append(f"  Tic {t.product}  serial {t.serial}  (bus {t.bus}, address {t.address})"
                     + ("   <- use the serial as rail.serial_number" if not t.note else f"  note: {t.note}"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    found = collect(probe=not getattr(args, "no_probe", False))
    if getattr(args, "json", False):
        print(json.dumps({k: ([dataclasses.asdict(x) for x in v] if isinstance(v, list) else v)
                          for k, v in found.items()}, indent=2))
    else:
        print(render(found))
    return 0
