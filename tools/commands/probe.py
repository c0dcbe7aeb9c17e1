"""``sectormap probe``: list the sectormap transceivers attached, with serials and versions.

Without ``--sim`` the real USB bus is searched through libusb (``libusb-package``); with
``--sim`` the simulated bench (the two nodes of the default simulated pair) is listed the
same way, through the same pyusb calls. Each line gives the args string that opens the
device, its serial, the firmware API version (``bcdDevice``) and firmware version; a
device whose API this host does not support is listed as incompatible with both versions.
"""

from __future__ import annotations

import argparse

from sectormap.firmware_iface import protocol
from sectormap.firmware_iface.devices import iter_sim_switch_urls, probe
from sectormap.tools.commands.common import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("probe", help="list attached transceivers (serials, API/firmware versions)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim", action="store_true", help="list the simulated node devices")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    devices = probe(sim=args.sim)
    switches = dict(iter_sim_switch_urls()) if args.sim else {}
    rows = []
    for info in devices:
        row = info.as_dict()
        if info.serial in switches:
            row["switch"] = switches[info.serial]
        rows.append(row)
    if args.json:
        print_json({"host_api_version": protocol.api_version_str(protocol.API_VERSION),
                    "devices": rows})
        return 0
    if not rows:
        print("no sectormap transceiver found"  # noqa: T201 - the command's output
              + ("" if args.sim else " (try --sim for the simulated devices)"))
        return 0
    for row in rows:
        state = "ok" if row["compatible"] else "INCOMPATIBLE"
        line = (f"{row['args']}  serial={row['serial']}  api={row['api_version']}  "
                f"firmware={row['firmware_version'] or '?'}  {state}")
        if row.get("switch"):
            line += f"  switch={row['switch']}"
        if row.get("error"):
            line += f"  ({row['error']})"
        print(line)  # noqa: T201 - the command's output
    return 0
