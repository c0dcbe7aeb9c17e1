"""``sectormap probe``: list the sectormap transceivers attached, with serials and versions.

Without ``--sim`` the real USB bus is searched through libusb (``libusb-package``); with
``--sim`` the simulated bench (the two nodes of the default simulated pair) is listed the
same way, through the same pyusb calls. Each line gives the args string that opens the
device, its serial, the firmware API version (``bcdDevice``) and firmware version; a
device whose API this host does not support is listed as incompatible with both versions;
one this user may not open is listed with the udev hint. The sector switches found are
listed after the transceivers (simulated ones with ``--sim``; on the real bus the
Mini-Circuits USB devices, VID 0x20CE: serial-line and Ethernet switches cannot be
discovered and are addressed by port or host).

Exit status: 0 when at least one transceiver was found, 1 when none was (like
``hackrf_info`` and ``uhd_find_devices``), so scripts can test for a radio.
"""

from __future__ import annotations

import argparse

from sectormap.firmware_iface import protocol
from sectormap.firmware_iface.devices import iter_sim_switch_urls, probe, probe_switches
from sectormap.tools.commands.common import print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("probe", help="list attached transceivers (serials, API/firmware versions)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim", action="store_true", help="list the simulated node devices")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


EXIT_NONE_FOUND = 1  # no transceiver found


def run(args: argparse.Namespace) -> int:
    devices = probe(sim=args.sim)
    switch_rows = [s.as_dict() for s in probe_switches(sim=args.sim)]
    rc = 0 if devices else EXIT_NONE_FOUND
    switches = dict(iter_sim_switch_urls()) if args.sim else {}
    rows = []
    for info in devices:
        row = info.as_dict()
        if info.serial in switches:
            row["switch"] = switches[info.serial]
        rows.append(row)
    if args.json:
        print_json({"host_api_version": protocol.api_version_str(protocol.API_VERSION),
                    "devices": rows, "switches": switch_rows})
        return rc
    if not rows:
        print("no sectormap transceiver found"  # noqa: T201 - the command's output
              + ("" if args.sim else " (try --sim for the simulated devices)"))
    for row in rows:
        state = "ok" if row["compatible"] else "INCOMPATIBLE"
        line = (f"{row['args']}  serial={row['serial']}  api={row['api_version']}  "
                f"firmware={row['firmware_version'] or '?'}  {state}")
        if row.get("switch"):
            line += f"  switch={row['switch']}"
        if row.get("error"):
            line += f"  ({row['error']})"
        print(line)  # noqa: T201 - the command's output
    for sw in switch_rows:
        where = f"  serial={sw['serial']}" if sw["serial"] else ""
        if sw["product_id"] is not None:
            where += f"  pid=0x{sw['product_id']:04x}"
        print(f"switch {sw['url']}{where}")  # noqa: T201 - the command's output
    return rc
