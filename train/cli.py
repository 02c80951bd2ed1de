"""The trainers' command-line entry: bad input as one line, not a traceback.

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
