#!/usr/bin/env python
"""2x3 montage of a foreign split's images for the README: each image at half size, with the outline of
every GT instance's visible mask (mask_visib) drawn thin in green (instances under 10% visible: red).

    python benchmarks/foreign_split/montage.py --data /work/data/foreign --out benchmarks/foreign_split/examples.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="/work/data/foreign")
    ap.add_argument("--out", default=str(Path(__file__).with_name("examples.png")))
    ap.add_argument("--images", default="0,1,2,3,4,5", help="six image ids (default %(default)s)")
    ap.add_argument("--scale", type=float, default=0.5)
    args = ap.parse_args(argv)

    from PIL import Image

    from scflow.bop import images, scene

    sdir = Path(args.data) / "test" / "000000"
    info = scene.load_scene_gt_info(sdir / "scene_gt_info.json")
    tiles = []
    for im_id in [int(x) for x in args.images.split(",")]:
        rgb = images.read_rgb(sdir / "rgb" / f"{im_id:06d}.png")
        h, w = rgb.shape[:2]
        size = (round(w * args.scale), round(h * args.scale))
        tile = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        for gt_id, e in enumerate(info[im_id]):
            m = images.read_mask(sdir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png").astype(np.uint8)
            m = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            colour = (0, 255, 0) if e["visib_fract"] >= 0.1 else (255, 0, 0)
            cv2.drawContours(tile, contours, -1, colour, 1, lineType=cv2.LINE_AA)
        tiles.append(tile)
    grid = np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:6])])
    img = Image.fromarray(grid).quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    img.save(args.out, optimize=True)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KB, {grid.shape[1]}x{grid.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
