"""`robotctl scan`: list what answers on a Protocol 1.0 bus (simulated or real, alike).

    robotctl scan --port sim:op2_1
    robotctl scan --port /dev/ttyUSB0 --baud 1000000 --ids 1-20,200

If a CM-730/740 answers at ID 200 with Dynamixel power off, the servos are switched on first
(and the output says so): otherwise they would be silent.
"""

from __future__ import annotations

import argparse
import contextlib

from robotctl.bus.devices import power_on_if_off, scan_servos, wait_until_answering
from robotctl.bus.link import DxlLink
from robotctl.errors import BusError, BusTimeout
from robotctl.ports import resolve_port
from robotctl.robot.control_table import CM_ID

ALL_IDS = range(0, 253)


def parse_ids(text: str) -> list[int]:
    """'1-20,200' -> [1, ..., 20, 200]."""
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise ValueError
                ids.extend(range(a, b + 1))
            else:
                ids.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"bad ID range {part!r} in {text!r} (expected e.g. 1-20,200)"
            ) from None
    bad = [i for i in ids if not 0 <= i <= 252]
    if bad:
        raise argparse.ArgumentTypeError(f"IDs must be 0..252, got {bad[0]}")
    return sorted(set(ids))


def _describe_ids(ids: list[int]) -> str:
    runs, start = [], None
    for k, i in enumerate(ids):
        if start is None:
            start = i
        if k + 1 == len(ids) or ids[k + 1] != i + 1:
            runs.append(f"{start}" if start == i else f"{start}-{i}")
            start = None
    return ",".join(runs)


def format_table(infos) -> str:
    rows = [("ID", "model", "firmware", "position", "voltage", "temp", "errors")]
    for s in infos:
        rows.append(
            (
                str(s.id),
                s.model_name,
                "-" if s.firmware is None else str(s.firmware),
                "-" if s.position_deg is None else f"{s.position_deg:+.1f} deg",
                "-" if s.voltage_v is None else f"{s.voltage_v:.1f} V",
                "-" if s.temperature_c is None else f"{s.temperature_c} C",
                s.error_names or "-",
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    return "\n".join(
        "  ".join(
            v.rjust(w) if c in (0, 2) else v.ljust(w)
            for c, (v, w) in enumerate(zip(r, widths, strict=True))
        ).rstrip()
        for r in rows
    )


def _wait_for_boot(link: DxlLink, ids: list[int]) -> None:
    """Give freshly powered servos their boot time: wait for the first likely one (an OP2's
    arm starts at ID 1) to answer, and scan regardless if it never does."""
    if ids:
        with contextlib.suppress(BusTimeout):
            wait_until_answering(link, 1 if 1 in ids else ids[0])


def run_scan(args) -> int:
    port = resolve_port(args.port)
    ids = args.ids if args.ids is not None else list(ALL_IDS)
    margin_s = None if args.margin_ms is None else args.margin_ms / 1e3
    link = DxlLink(port, args.baud, retries=args.retries, margin_s=margin_s)
    link.open()
    try:
        print(f"scanning {port} at {args.baud} bps, IDs {_describe_ids(ids)}", flush=True)
        if not args.no_power:
            try:
                if power_on_if_off(link, args.controller_id):
                    print(
                        f"ID {args.controller_id} (sub-controller) answered with Dynamixel power "
                        "off: switched it on (register 24 = 1)",
                        flush=True,
                    )
                    _wait_for_boot(link, [i for i in ids if i != args.controller_id])
            except BusError as e:  # no sub-controller here (a bare servo chain): scan anyway
                print(f"no sub-controller powering the bus ({e})", flush=True)
        found = scan_servos(link, ids)
    finally:
        link.close()
    if not found:
        print("nothing answered: check the port, the baud and the power")
        return 1
    print(format_table(found))
    print(f"{len(found)} device(s)")
    return 0


def register(subparsers) -> tuple:
    p = subparsers.add_parser(
        "scan",
        help="list the devices that answer on a Protocol 1.0 bus",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--port", required=True, help="device path or sim:NAME (robotctl sim)")
    p.add_argument("--baud", type=int, default=1_000_000, help="bps (default 1000000)")
    p.add_argument(
        "--ids", type=parse_ids, default=None, help="IDs to ping, e.g. 1-20,200 (default 0-252)"
    )
    p.add_argument(
        "--controller-id",
        type=int,
        default=CM_ID,
        help=f"sub-controller ID that switches Dynamixel power (default {CM_ID})",
    )
    p.add_argument(
        "--no-power", action="store_true", help="do not switch Dynamixel power on before scanning"
    )
    p.add_argument("--retries", type=int, default=1, help="retries per damaged answer")
    p.add_argument(
        "--margin-ms",
        type=float,
        default=None,
        help="status-packet timeout margin over wire time (default: by port type, docs/bus.md)",
    )
    p.set_defaults(func=run_scan)
    return ()
