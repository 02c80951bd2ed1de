"""The cubin reader behind eval/precompile.py: register and spill figures without a GPU."""

import pytest
import warp as wp

from eval.precompile import cubin_kernel_resources


def test_cubin_resources_of_the_kinematics_module(tmp_path):
    import kernels.kinematics

    wp.init()
    module = wp.get_module(kernels.kinematics.__name__)
    try:
        paths = wp.compile_aot_module(module, arch=90, module_dir=tmp_path, use_ptx=False)
    except Exception as e:  # NVRTC ships with warp-lang; a build without it cannot run this
        pytest.skip(f"no CUDA compiler in this Warp build: {e!r}"[:200])
    res = cubin_kernel_resources(paths[-1])
    names = {k.split("_cuda_kernel")[0].rsplit("_", 1)[0] for k in res}
    assert {"kinematics_kernel", "fk_batch_kernel"} <= names, names
    for kernel, r in res.items():
        assert 16 <= r["registers"] <= 255, (kernel, r)
        assert 0 <= r["local_bytes"] < 1 << 20, (kernel, r)


def test_cubin_reader_rejects_other_files(tmp_path):
    p = tmp_path / "not.cubin"
    p.write_bytes(b"not an elf file")
    with pytest.raises(ValueError, match="not a 64-bit ELF cubin"):
        cubin_kernel_resources(p)
