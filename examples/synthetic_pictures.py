"""Example pictures of synthetic frames: the camera image with the LiDAR points drawn on it.

Usage:
  python examples/synthetic_pictures.py [OUT_DIR] [--seeds 0 3 6 ...]

Writes ``OUT_DIR/synthetic_seed{N}.png`` (default ``docs/images``) for each
seed at the full 375x1242 size: the camera image with the frame's LiDAR
points (``Frame.points_cam``, projected with ``Frame.K``, 3x3 pixel dots)
coloured by depth (turbo colormap, red = near, blue = 80 m and beyond). The
beams span +2 to -24.9 deg, so the upper part of the image shows the bare
render. The pictures are stored as 256-colour PNGs to stay small.
"""

from __future__ import annotations

import argparse
import pathlib

from PIL import Image

from lccnet_jax.data.synthetic import SyntheticConfig, synthetic_frame
from lccnet_jax.visualize import overlay_points

DEFAULT_SEEDS = (0, 3, 6, 11)


def example_picture(seed: int, *, config: SyntheticConfig = SyntheticConfig()):
    """``(H, W, 3)`` uint8: the frame's image with its LiDAR points coloured by depth."""
    frame = synthetic_frame(seed, config=config)
    return overlay_points(frame.image, frame.points_cam, frame.K, max_depth_m=80.0, radius=1)


def write_examples(out_dir: pathlib.Path, seeds=DEFAULT_SEEDS) -> list[pathlib.Path]:
    """Writes one ``synthetic_seed{N}.png`` per seed; returns the paths."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in seeds:
        path = out_dir / f"synthetic_seed{seed}.png"
        picture = Image.fromarray(example_picture(seed))
        picture.quantize(256).save(path, optimize=True)
        paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", type=pathlib.Path, default=pathlib.Path("docs/images"))
    parser.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS))
    args = parser.parse_args()
    for path in write_examples(args.out_dir, args.seeds):
        print(f"{path}  {path.stat().st_size // 1024} KB")


if __name__ == "__main__":
    main()
