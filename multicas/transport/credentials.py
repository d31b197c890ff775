"""``multicas credentials``: make a run's credentials file (one random password per identity, mode 0600).

::

    multicas credentials --out demo.credentials --robots 4
    multicas credentials --out demo.credentials --robots 4 --split   # also demo.credentials.d/USER, one line each

Give the whole file to the listening pieces (the router, or a ``--listen`` service: it is their dictionary
of admitted users) and to ``multicas run --credentials``; ``--split`` also writes one file per identity,
so that each other process can be given only its own password.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from multicas.errors import ConfigError
from multicas.transport.process import OneLineParser, bounded_int
from multicas.transport.security import generate_credentials, identities, split_credentials


def credentials_main(argv: Sequence[str] | None = None) -> int:
    """Write the credentials file; returns 0, or 2 with one line on stderr for bad input."""
    parser = OneLineParser(prog="multicas credentials", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--out", required=True, type=Path, help="the file to write (must not exist)")
    parser.add_argument(
        "--robots", type=bounded_int(0, 64), default=4, help="robot_N identities to include (default %(default)s)"
    )
    parser.add_argument("--user", action="append", default=[], help="an extra identity (repeatable)")
    parser.add_argument("--split", action="store_true", help="also write OUT.d/USER with each identity's line only")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    try:
        credentials = generate_credentials(args.out, [*identities(args.robots), *args.user])
        if args.split:
            split_credentials(credentials, args.out.with_name(args.out.name + ".d"))
    except ConfigError as err:
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    sys.stderr.write(f"wrote {len(credentials.users)} identities to {args.out} (mode 0600)\n")
    return 0


if __name__ == "__main__":
    sys.exit(credentials_main())
