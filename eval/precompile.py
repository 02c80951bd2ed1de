"""Compile our CUDA kernels ahead of time into Warp's kernel cache, on a machine without a GPU.

    WARP_CACHE_PATH=.devstage/kernel-cache python -m eval.precompile --arch 90 --block-dims 256

A GPU machine whose kernel cache holds these files (same Warp version, same sources) loads them
instead of compiling (run the program with ``wp.config.cuda_output = "cubin"``, e.g.
``eval.bench --cuda-output cubin``). Module hashes depend on the launch block size, so every
block size to be launched needs its own build.
"""

import argparse
import importlib
import time

MODULES = ("kernels.kinematics", "kernels.step")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", type=int, nargs="+", default=[90], help="SM architectures (90: H100/H200)")
    p.add_argument("--block-dims", type=int, nargs="+", default=[256])
    args = p.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.init()
    for name in MODULES:
        module = wp.get_module(importlib.import_module(name).__name__)
        for block_dim in args.block_dims:
            module.options["block_dim"] = block_dim
            for arch in args.arch:
                t0 = time.perf_counter()
                paths = wp.compile_aot_module(module, arch=arch, use_ptx=False)
                print(f"{name} block_dim={block_dim} sm_{arch}: {paths[-1]} ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
