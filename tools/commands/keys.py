"""``sectormap keys``: create CURVE key pairs for the map stream."""

from __future__ import annotations

import argparse
from pathlib import Path

from sectormap.tools.stream.net import create_key_pair


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="create CURVE key pairs for the map stream",
                       description="Create NAME.key (public) and NAME.key_secret in DIR for "
                                   "each NAME. Give servers the clients' .key files in their "
                                   "authorised directory; give clients the server's .key.")
    p.add_argument("directory", type=Path)
    p.add_argument("names", nargs="+", metavar="NAME")
    p.set_defaults(func=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    for name in args.names:
        pub, sec = create_key_pair(args.directory, name)
        print(f"{name}: public {pub}  secret {sec}")  # noqa: T201 - the command's output
    return 0
