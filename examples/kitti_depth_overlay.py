"""Library example: load a KITTI frame, build its depth image on device, save overlays.

    python examples/kitti_depth_overlay.py ../shared/kitti/odometry 90 000000 --out outputs/demo

Writes ``overlay.png`` (LiDAR points coloured by depth on the RGB image),
``depth.png`` (the Z-buffer depth image) and ``network_input_depth.png`` (the
256x512 depth channel the network sees), and a miscalibrated overlay.
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import numpy as np

from lccnet_jax import geometry
from lccnet_jax.data import KittiOdometry
from lccnet_jax.visualize import depth_to_color, overlay_points, save_png


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="KITTI odometry root (holds sequences/)")
    ap.add_argument("sequence")
    ap.add_argument("frame")
    ap.add_argument("--out", default="outputs/demo")
    args = ap.parse_args()
    out = pathlib.Path(args.out)

    frame = KittiOdometry(args.root, args.sequence).load(args.frame)
    depth = jax.jit(geometry.depth_image, static_argnames="image_hw")(
        frame.points_cam, frame.K, image_hw=frame.image_hw
    )
    net_depth = geometry.prepare_depth(depth[None])[0, ..., 0]  # (256, 512), depth / 80

    # A small random miscalibration (+-0.3 m, +-3 deg per axis), for comparison.
    G = geometry.sample_decalibration(jax.random.PRNGKey(0), max_translation_m=0.3, max_rotation_deg=3.0)
    points_seen = geometry.transform_points(G, frame.points_cam)

    print(f"{frame.sequence}/{frame.frame_id}: {len(frame.points_cam)} points, "
          f"{int((np.asarray(depth) > 0).sum())} pixels with depth, image {frame.image_hw}")
    for name, img in [
        ("overlay.png", overlay_points(frame.image, frame.points_cam, frame.K)),
        ("overlay_miscalibrated.png", overlay_points(frame.image, np.asarray(points_seen), frame.K)),
        ("depth.png", depth_to_color(np.asarray(depth))),
        ("network_input_depth.png", depth_to_color(np.asarray(net_depth) * geometry.DEPTH_SCALE_M)),
    ]:
        print("wrote", save_png(out / name, img))


if __name__ == "__main__":
    main()
