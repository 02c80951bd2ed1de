"""The trainers' command-line entry: bad input as one line, not a traceback; which flags were given.

A missing file or a bad field raises FileNotFoundError or ValueError deep inside a trainer, with a
message that names the file and field; run from the shell, that message is what the user needs.
``python -m train.X`` calls ``run_main(main)``: such an error prints ``error: <message>`` and exits
with status 2. WARP_SIM_TRACEBACK=1 keeps the traceback. Called as functions (tests, eval.ablations)
the mains still raise.
"""

from __future__ import annotations

import os
import sys


def run_main(main) -> int:
    try:
        main()
    except (FileNotFoundError, ValueError) as err:
        if os.environ.get("WARP_SIM_TRACEBACK"):
            raise
        print(f"error: {err}\n(WARP_SIM_TRACEBACK=1 shows where it was raised)", file=sys.stderr)
        return 2
    return 0


def given_flags(argv: list[str] | None) -> set[str]:
    """The long flags of a command line, without dashes and values, '_' read as '-': e.g.
    {"env.action-mode", "env.no-zero-out-far", "num-worlds"}. A trainer tells a setting given on
    the command line from one left at its default with it (a value equal to the default included)."""
    argv = sys.argv[1:] if argv is None else argv
    return {a[2:].split("=", 1)[0].replace("_", "-") for a in argv if a.startswith("--") and len(a) > 2}


def given_env_fields(flags: set[str] | None, fields) -> set[str] | None:
    """Which of the ImitationConfig ``fields`` the flags set (--env.NAME or --env.no-NAME); None
    when the flags are unknown (a trainer called from code)."""
    if flags is None:
        return None
    return {f for f in fields if f"env.{f.replace('_', '-')}" in flags or f"env.no-{f.replace('_', '-')}" in flags}
