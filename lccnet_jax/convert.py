"""Convert PyTorch weights to an orbax checkpoint that loads without torch.

Usage::

    python -m lccnet_jax.convert lccnet   kitti_iter1.tar      OUT_DIR [--input-hw 256 512]
    python -m lccnet_jax.convert resnet18 resnet18-f37072fd.pth OUT_DIR

``lccnet`` reads an original LCCNet training checkpoint (``{config, epoch,
state_dict, optimizer, ...}``); ``resnet18`` a torchvision ResNet-18 (the RGB
tower, ``fc`` dropped). Read the result with
``lccnet_jax.models.load_converted(OUT_DIR)`` or ``load_converted_model``.
"""

from __future__ import annotations

import argparse
import sys

import jax

from lccnet_jax.models import convert as conv


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lccnet_jax.convert", description=__doc__.split("\n\n")[0])
    parser.add_argument("kind", choices=["lccnet", "resnet18"], help="what the input file holds")
    parser.add_argument("input", help="PyTorch .tar / .pth file")
    parser.add_argument("out_dir", help="orbax checkpoint directory to create")
    parser.add_argument("--input-hw", type=int, nargs=2, metavar=("H", "W"), default=None,
                        help="LCCNet input size (default: inferred from fc1, 1:2 aspect)")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="allow arbitrary pickled objects (weights_only=False); trusted files only")
    parser.add_argument("--force", action="store_true", help="overwrite OUT_DIR")
    args = parser.parse_args(argv)
    try:
        state = conv.read_torch_state_dict(args.input, trust_pickle=args.trust_pickle)
        if args.kind == "lccnet":
            config, variables = conv.convert_lccnet_state_dict(
                state, input_hw=tuple(args.input_hw) if args.input_hw else None, source=args.input)
        else:
            if args.input_hw:
                parser.error("--input-hw applies to 'lccnet' only")
            config, variables = conv.convert_resnet18_state_dict(state, source=args.input)
        out = conv.save_converted(args.out_dir, variables, kind=args.kind, config=config,
                                  source=args.input, force=args.force)
    except (conv.CheckpointError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    n = sum(v.size for v in jax.tree_util.tree_leaves(variables["params"]))
    print(f"wrote {args.kind} ({n:,} parameters, config {config}) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
