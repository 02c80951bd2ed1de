"""Write the shipped, act-only weights of a training checkpoint, or a warm start of it.

    python -m train.export_policy runs/NAME/latest.pt policy.safetensors [--dtype bf16|fp32]
    python -m train.export_policy warm.safetensors policy.safetensors    # from a warm-start file
    python -m train.export_policy runs/NAME/latest.pt warm.safetensors --warm-start
        # networks and normalisers without Adam, for --init-from (train/warm_start.py)
    python -m train.export_policy phc_plus.safetensors p0.safetensors --primitive 0
        # one primitive of a PHC+ export as a policy of its own (its weights as stored)
    python -m train.export_policy pulse.safetensors checkpoints/pulse/pulse.safetensors --max-file-mb 19
        # any of our .safetensors files again as it is, in files of at most 19 MB (the first file
        # lists its shards beside it; every reader is given the first)
"""

from __future__ import annotations

import argparse

import torch

from train.policy import export_files, export_policy, export_primitive, reshard_safetensors
from train.warm_start import export_warm_start

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32, "fp16": torch.float16}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m train.export_policy", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="training checkpoint (.pt) or warm-start file (.safetensors)")
    parser.add_argument("out", help="output .safetensors path")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="bf16", help="network weight dtype")
    parser.add_argument("--warm-start", action="store_true",
                        help="write actor, critic and both normalisers of a .pt checkpoint (train/warm_start.py)")
    parser.add_argument("--primitive", type=int, default=None, metavar="K",
                        help="the checkpoint is a PHC+ export (phc_plus.safetensors): write its primitive K, "
                             "its weights in the dtype stored (--dtype does not apply)")
    parser.add_argument("--max-file-mb", type=float, default=None, metavar="MB",
                        help="re-write the .safetensors file as it is (a policy, warm start, PHC+ or PULSE export) "
                             "in files of at most MB megabytes (10^6 bytes), instead of exporting")
    args = parser.parse_args(argv)
    if args.max_file_mb is not None:
        if args.primitive is not None or args.warm_start:
            parser.error("--max-file-mb re-writes a file as it is: not with --primitive or --warm-start")
        if not 0 <= args.max_file_mb < float("inf"):  # NaN fails too
            parser.error(f"--max-file-mb must be a number >= 0 (0: one file), got {args.max_file_mb}")
        path = reshard_safetensors(args.checkpoint, args.out, int(args.max_file_mb * 1e6))
        print("wrote " + ", ".join(str(f) for f in export_files(path)))
        return
    if args.primitive is not None:
        if args.warm_start:
            parser.error("--primitive and --warm-start: a PHC+ export holds no critic")
        path = export_primitive(args.checkpoint, args.primitive, args.out)
        print(f"wrote {path}")
        return
    export = export_warm_start if args.warm_start else export_policy
    path = export(args.checkpoint, args.out, dtype=DTYPES[args.dtype])
    print(f"wrote {path}")


if __name__ == "__main__":
    import sys

    from train.cli import run_main

    sys.exit(run_main(main))
