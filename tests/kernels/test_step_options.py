"""WARP_SIM_MAX_UNROLL: the loop-unroll limit of the step modules, read when they are imported."""

import os
import subprocess
import sys

import pytest

from kernels.types import step_kernel_options, step_module_options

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


def test_spill_to_shared_is_off_by_default_and_checks_its_value(monkeypatch):
    monkeypatch.delenv("WARP_SIM_SPILL_TO_SHARED", raising=False)
    assert step_kernel_options() == {}  # the module hashes of the precompiled cache
    for bad in ("0", "sixty-four", "2048", "64.0"):
        monkeypatch.setenv("WARP_SIM_SPILL_TO_SHARED", bad)
        with pytest.raises(ValueError, match="WARP_SIM_SPILL_TO_SHARED must be a block size from 1 to 1024"):
            step_kernel_options()


def test_spill_to_shared_reaches_the_step_kernels_and_bounds_the_block_size():
    # a fresh interpreter (read at import); building a Simulator compiles no step kernel
    code = """
import warp as wp, kernels.step as a, kernels.step_staged as b
from warp_sim import Simulator, smpl_humanoid
want = {"launch_bounds": 64, "enable_cuda_smem_spilling": True}
kernels = [a.step_kernel] + [getattr(b, k) for k in dir(b) if k.endswith("_kernel")]
print("options", all(all(k.options.get(o) == v for o, v in want.items()) for k in kernels), len(kernels))
model = smpl_humanoid()
Simulator(model, num_worlds=2, device="cpu", block_dim=64)
try:
    Simulator(model, num_worlds=2, device="cpu", block_dim=128)
except ValueError as e:
    print("refused", e)
"""
    env = dict(os.environ, WARP_SIM_SPILL_TO_SHARED="64", PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    assert "options True 9" in out.stdout, out.stdout + out.stderr
    assert "refused block_dim 128 exceeds the step kernels' launch bounds of 64 threads" in out.stdout, out.stdout
