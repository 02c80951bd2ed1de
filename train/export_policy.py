"""Write the shipped, act-only weights of a training checkpoint.

    python -m train.export_policy runs/NAME/latest.pt policy.safetensors [--dtype bf16|fp32]
    python -m train.export_policy warm.safetensors policy.safetensors    # from a warm-start file
"""

from __future__ import annotations

import argparse

import torch

from train.policy import export_policy

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32, "fp16": torch.float16}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m train.export_policy", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="training checkpoint (.pt) or warm-start file (.safetensors)")
    parser.add_argument("out", help="output .safetensors path")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="bf16", help="actor weight dtype")
    args = parser.parse_args(argv)
    path = export_policy(args.checkpoint, args.out, dtype=DTYPES[args.dtype])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
