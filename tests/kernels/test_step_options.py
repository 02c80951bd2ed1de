"""WARP_SIM_MAX_UNROLL: the loop-unroll limit of the step modules, read when they are imported."""

import os
import subprocess
import sys

import pytest

from kernels.types import step_module_options

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_default_leaves_warps_unroll_limit(monkeypatch):
    monkeypatch.delenv("WARP_SIM_MAX_UNROLL", raising=False)
    assert step_module_options() == {"enable_backward": False}  # the module hash of the precompiled cache


def test_bad_value_is_named(monkeypatch):
    for bad in ("0", "two", "-1", "2.5"):
        monkeypatch.setenv("WARP_SIM_MAX_UNROLL", bad)
        with pytest.raises(ValueError, match="WARP_SIM_MAX_UNROLL must be a whole number >= 1"):
            step_module_options()


def test_the_limit_reaches_both_step_modules():
    # a fresh interpreter: the option is read once, at import (no kernel is compiled here)
    code = ("import warp as wp, kernels.step as a, kernels.step_staged as b; "
            "print(wp.get_module(a.__name__).options['max_unroll'], wp.get_module(b.__name__).options['max_unroll'])")
    env = dict(os.environ, WARP_SIM_MAX_UNROLL="2", PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["2", "2"], out.stdout + out.stderr
