"""Packaging: only ``warp_sim`` is installed (setup.cfg); ``kernels``, ``train`` and ``eval`` are
generic top-level names that other distributions also use, so they are importable from the
checkout only. Importing warp_sim puts the checkout root (the folder holding warp_sim/ and
kernels/) first on sys.path, and checks that ``kernels`` is this project's, not another
package's of the same name. An installed wheel therefore never writes or shadows a top-level
``kernels``/``train``/``eval`` in site-packages; warp_sim itself needs the checkout
(``pip install -e .``). docs/architecture.md explains the choice.
"""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))


def use_checkout_packages() -> None:
    marker = os.path.join(ROOT, "kernels", "layout.py")
    if not os.path.isfile(marker):
        raise ImportError(f"warp_sim needs the kernels/ package of its checkout, and {ROOT} has none: "
                          "install warp-humanoid from a checkout with `pip install -e .`")
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    import kernels

    found = os.path.dirname(os.path.realpath(kernels.__file__))
    if found != os.path.join(ROOT, "kernels"):
        raise ImportError(f"the module 'kernels' was imported from {found}, not from this checkout "
                          f"({ROOT}/kernels): another package uses the name; import warp_sim first")
