"""pymavlink's ``mavlogdump.py`` with this project's dialect, so that the allocator's own messages show by name
(MPCA_SURFACE_COMMANDS, not UNKNOWN_53004) next to common.xml's::

    mpca-allocator --mavlink udpin:127.0.0.1:14560 --mavlink-tlog allocator.tlog ...
    python tools/mavlogdump.py allocator.tlog                       # every frame, in and out
    python tools/mavlogdump.py --types MPCA_ALLOCATOR_STATUS allocator.tlog
    python tools/mavlogdump.py --format json allocator.tlog

Every option is mavlogdump's own (``--help``). pymavlink looks a dialect up as ``pymavlink.dialects.v20.<name>``;
this wrapper registers the committed codec (``schemas/mavlink_mpca.py``) under that name as ``mpca``, selects it
and MAVLink 2, then runs mavlogdump. The same two lines make any pymavlink tool or script read the dialect.
"""
from __future__ import annotations

import os
import runpy
import sys

import pymavlink.dialects.v20 as dialects_v20

from mpca.schemas import mavlink_mpca

DIALECT = "mpca"


def register_dialect() -> None:
    """Make ``mavutil.set_dialect("mpca")`` (and so ``--dialect mpca``) load this project's codec."""
    os.environ["MAVLINK20"] = "1"
    sys.modules[f"pymavlink.dialects.v20.{DIALECT}"] = mavlink_mpca
    setattr(dialects_v20, DIALECT, mavlink_mpca)


def main(argv: list[str] | None = None) -> None:
    register_dialect()
    sys.argv = ["mavlogdump.py", "--dialect", DIALECT, *(sys.argv[1:] if argv is None else argv)]
    runpy.run_module("pymavlink.tools.mavlogdump", run_name="__main__")


if __name__ == "__main__":
    main()
