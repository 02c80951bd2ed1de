"""Moved to :mod:`warp_sim.io_atomic` (the project's one atomic-write helper); kept as an import
alias until the video writer imports it from there."""

from ..io_atomic import atomic_output, check_output_path  # noqa: F401
