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


def check_device(device: str) -> str:
    """``device`` when torch and Warp can both run on it here ("cpu", "cuda" or "cuda:N" of a
    present GPU), else a ValueError saying why (a name like "gpu7" was torch's RuntimeError, a
    CUDA device on a CPU-only torch an AssertionError, both deep in the first tensor)."""
    import re

    import torch

    if device == "cpu":
        return device
    match = re.fullmatch(r"cuda(?::(\d+))?", device)
    if match is None:
        raise ValueError(f"--device {device!r}: expected cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ValueError(f"--device {device}: torch ({torch.__version__}, {build}) finds no CUDA device here; "
                         "give --device cpu")
    index = int(match.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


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
