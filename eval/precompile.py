"""Compile our CUDA kernels ahead of time into Warp's kernel cache, on a machine without a GPU.

    WARP_CACHE_PATH=.devstage/kernel-cache python -m eval.precompile --arch 90

A GPU machine whose kernel cache holds these files (same Warp version, same sources) loads them
instead of compiling (run the program with ``wp.config.cuda_output = "cubin"``, e.g.
``eval.bench --cuda-output cubin``). Module hashes depend on the launch block size, so every
block size to be launched needs its own build.
"""

import argparse
import importlib
import struct
import time

MODULES = ("kernels.kinematics", "kernels.motion", "kernels.episodes", "kernels.observations", "kernels.rewards")
# the Simulator launches every kernel of these at its own block_dim (default 64)
STEP_MODULES = ("kernels.step", "kernels.step_staged")
# launched at the block size they declare (TILE_LANES): the tiled layout's lanes per world
FIXED_BLOCK_MODULES = ("kernels.step_tiled",)

# attributes of the cubin's .nv.info section (values per kernel symbol)
_EIATTR_FRAME_SIZE = 0x11  # bytes of local memory per thread (register spills, local arrays)
_EIATTR_REGCOUNT = 0x2F


def cubin_kernel_resources(path) -> dict[str, dict[str, int]]:
    """Registers and local-memory frame per thread of every kernel in a CUDA cubin (ELF64),
    read from its section table, so register pressure can be checked without a GPU or the
    CUDA binary tools."""
    data = open(path, "rb").read()
    if data[:4] != b"\x7fELF" or data[4] != 2:
        raise ValueError(f"{path}: not a 64-bit ELF cubin")
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names_off = sections[shstrndx][4]

    def name(sec):
        return data[names_off + sec[0]:].split(b"\0", 1)[0].decode()

    # a kernel's .text section carries the index of its symbol in sh_info
    kernel_of_symbol = {sec[7] & 0xFFFFFF: name(sec)[len(".text."):] for sec in sections
                        if name(sec).startswith(".text.")}
    out = {k: {} for k in kernel_of_symbol.values()}
    for sec in sections:
        if name(sec) != ".nv.info":
            continue
        off, end = sec[4], sec[4] + sec[5]
        while off < end:
            fmt, attr = data[off], data[off + 1]
            off += 2
            if fmt == 0x04:  # sized value
                size = struct.unpack_from("<H", data, off)[0]
                off += 2
                if size == 8 and attr in (_EIATTR_REGCOUNT, _EIATTR_FRAME_SIZE):
                    sym, value = struct.unpack_from("<II", data, off)
                    kernel = kernel_of_symbol.get(sym)
                    if kernel is not None:
                        key = "registers" if attr == _EIATTR_REGCOUNT else "local_bytes"
                        out[kernel][key] = value
                off += size
            elif fmt == 0x03:
                off += 2
            elif fmt == 0x02:
                off += 1
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", type=int, nargs="+", default=[90], help="SM architectures (90: H100/H200)")
    p.add_argument("--block-dims", type=int, nargs="+", default=[64, 256],
                   help="the env and kinematics kernels: 256 (Warp's default) and 64 (the staged step's)")
    p.add_argument("--step-block-dims", type=int, nargs="+", default=[64],
                   help="the step modules: the Simulator's block_dim (default 64)")
    args = p.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.init()
    for name in MODULES + STEP_MODULES + FIXED_BLOCK_MODULES:
        py_module = importlib.import_module(name)
        module = wp.get_module(py_module.__name__)
        block_dims = args.block_dims
        if name in STEP_MODULES:
            block_dims = args.step_block_dims
        elif name in FIXED_BLOCK_MODULES:
            block_dims = [py_module.TILE_LANES]
        for block_dim in block_dims:
            module.options["block_dim"] = block_dim
            for arch in args.arch:
                t0 = time.perf_counter()
                paths = wp.compile_aot_module(module, arch=arch, use_ptx=False)
                print(f"{name} block_dim={block_dim} sm_{arch}: {paths[-1]} ({time.perf_counter() - t0:.1f} s)")
                for kernel, res in cubin_kernel_resources(paths[-1]).items():
                    print(f"  {kernel.split('_cuda_kernel')[0]}: {res}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
