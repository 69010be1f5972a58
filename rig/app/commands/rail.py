"""``rigd rail status|home|move MM|unlock|stop``: drive a configured rail by hand for bring-up."""

from __future__ import annotations

import argparse
import dataclasses
import logging

from capture.rail.base import RailConfig
from capture.rail.factory import make_rail
from rig.app.commands.args import add_rig_arg
from rig.errors import ConfigError

log = logging.getLogger("rigd.app.commands.rail")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "rail",
        help="status, home, move or unlock the moving-eye rail",
        description="Talk to the rail of a rig file (or a port given here). status only looks: "
        "it never unlocks, homes or energizes.",
    )
    p.add_argument("action", choices=("status", "home", "move", "unlock", "stop"))
    p.add_argument("mm", nargs="?", type=float, help="target position in mm (for move)")
    add_rig_arg(p, "rig file with a rail section (default: none)")
    p.add_argument("--port", help="override rail.port (a device or pyserial URL)")
    p.add_argument("--backend", choices=("grbl", "tic"), help="override rail.backend")
    p.add_argument("--serial-number", help="override rail.serial_number (tic)")
    p.set_defaults(func=run)


def rail_config(args: argparse.Namespace) -> RailConfig:
    rail = None
    if args.rig:
        from rig.app.config import load_rig  # the rig file's config pulls in torch

        rail = load_rig(args.rig).rail
        if rail is None and not (args.port or args.serial_number):
            raise ConfigError(f"rig file {args.rig!r} has no rail section; add one (see rig/examples/moving-eye.yaml)")
    if rail is None:
        if not (args.port or args.serial_number or args.backend == "tic"):
            raise ConfigError(
                "no rail configured: pass --rig FILE with a rail section (see "
                "rig/examples/moving-eye.yaml) or --port PORT; `rigd devices` lists serial ports"
            )
        rail = RailConfig()
    changes = {}
    if args.backend:
        changes["backend"] = args.backend
    if args.port:
        changes["port"] = args.port
        changes.setdefault("backend", args.backend or "grbl")
    if args.serial_number:
        changes["serial_number"] = args.serial_number
        changes.setdefault("backend", args.backend or "tic")
    # Bring-up never homes by surprise: `rigd rail home` is the explicit way.
    return dataclasses.replace(rail, home_on_start=False, **changes)


def run(args: argparse.Namespace, **rail_kwargs) -> int:
    """Run one rail action; ``rail_kwargs`` go to the backend (test seams)."""
    if args.action == "move" and args.mm is None:
        raise ConfigError("rigd rail move: expected a target in mm, e.g. `rigd rail move 40`")
    if args.action != "move" and args.mm is not None:
        raise ConfigError(f"rigd rail {args.action}: takes no position, got {args.mm:g}")
    cfg = rail_config(args)
    passive = args.action in ("status", "stop")
    rail = make_rail(cfg, passive=passive, **rail_kwargs)
    if args.action == "move":
        rail.check_target(args.mm)  # before touching the device
    with rail:
        if args.action == "home":
            rail.home()
        elif args.action == "move":
            if not rail.position_known and not getattr(rail, "locked", False):
                log.warning("rail position is not referenced (not homed): moving relative to where it "
                            "was switched on; `rigd rail home` references it")
            x = rail.move_to(args.mm)
            print(f"moved to {x:.3f} mm")
        elif args.action == "unlock":
            if hasattr(rail, "unlock"):
                rail.unlock()
            else:
                raise ConfigError(f"rigd rail unlock: the {cfg.backend} backend has no alarm lock; use home")
        elif args.action == "stop":
            rail.stop()
        print(rail.status().describe())
    return 0
