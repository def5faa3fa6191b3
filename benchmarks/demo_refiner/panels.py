"""Before/after panel per object: one held-out instance of every object, initial pose (red) and refined pose
(green) as contours on the image crop, with the ADD(-S) of both (mm and in diameters).

The instance is drawn at random (seeded) among each object's instances that are at least half visible, not
picked by its result, so the panel shows a typical case. Reads the init and refined CSVs that
`evaluate.py` leaves in its work folder (or any pair of BOP19 CSVs of the same split).

    python benchmarks/demo_refiner/panels.py --data /work/data/demo_synth --split test \
        --init benchmarks/demo_refiner/_work_detector_c1/init.csv \
        --refined benchmarks/demo_refiner/_work_detector_c1/refined.csv --out benchmarks/demo_refiner/panels.png
"""

from __future__ import annotations

import argparse

import numpy as np


def crop_box(mask: np.ndarray, pad: float = 0.35, size: int = 160) -> tuple[int, int, int]:
    """Square box (x0, y0, side) around a silhouette, grown by `pad` of its size, at least `size` px."""
    ys, xs = np.nonzero(mask)
    cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
    side = int(max(xs.max() - xs.min(), ys.max() - ys.min()) * (1 + 2 * pad))
    side = max(side, 48)
    return int(cx - side / 2), int(cy - side / 2), side


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="/work/data/demo_synth")
    ap.add_argument("--split", default="test")
    ap.add_argument("--init", required=True)
    ap.add_argument("--refined", required=True)
    ap.add_argument("--out", default="benchmarks/demo_refiner/panels.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tile", type=int, default=200)
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)

    import cv2
    import torch

    from scflow.bop.dataset import BopDataset
    from scipy.spatial import cKDTree

    from scflow.bop.models import is_symmetric, load_models
    from scflow.bop.results import read_results_csv
    from scflow.render import create_renderer
    from scflow.visualize import GREEN, RED, draw_contours, render_masks, save_png

    ds = BopDataset(args.data)
    sp = ds.split(args.split)
    init = {(e.scene_id, e.im_id, e.obj_id, i): e for i, e in enumerate(read_results_csv(args.init))}
    refined = read_results_csv(args.refined)
    # Rows of both CSVs are in the same order (refine keeps the init order): pair by position.
    pairs = list(zip(init.values(), refined))
    infos = ds.models_info
    meshes = load_models(ds.models_dir, sorted(infos))
    renderer = create_renderer("gl")
    for o, m in meshes.items():
        renderer.add_mesh(o, m)
    rng = np.random.default_rng(args.seed)
    tiles = []
    for obj_id in sorted(infos):
        cands = []
        for a, b in pairs:
            if a.obj_id != obj_id:
                continue
            gts = sp.gt(a.scene_id, a.im_id)
            info = sp.gt_info(a.scene_id, a.im_id)
            # the GT instance this estimate started from: the nearest of its object's instances
            g = min(
                (k for k, gt in enumerate(gts) if gt.obj_id == obj_id),
                key=lambda k: np.linalg.norm(np.asarray(gts[k].t).ravel() - np.asarray(a.t).ravel()),
            )
            vf = info[g]["visib_fract"] if isinstance(info[g], dict) else getattr(info[g], "visib_fract", 1.0)
            if float(vf) >= 0.5:
                cands.append((a, b, gts[g]))
        if not cands:
            continue
        a, b, gt = cands[int(rng.integers(len(cands)))]
        img = sp.rgb(a.scene_id, a.im_id)
        K, _ = sp.camera(a.scene_id, a.im_id)
        H, W = img.shape[:2]

        def pose(R, t):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = np.asarray(R).reshape(3, 3), np.asarray(t).ravel()
            return T

        Ts = torch.tensor(np.stack([pose(a.R, a.t), pose(b.R, b.t), pose(gt.R, gt.t)]), dtype=torch.float32)
        masks = render_masks(renderer, [obj_id] * 3, Ts, torch.tensor(np.stack([K] * 3)), (H, W))
        pts = np.asarray(meshes[obj_id].sample_points(1000, seed=obj_id), dtype=np.float64)

        T_gt = Ts[2].double().numpy()
        p_gt = pts @ T_gt[:3, :3].T + T_gt[:3, 3]

        def add(T):  # ADD, or ADD-S (nearest GT point) for a symmetric object, as the evaluation
            p = pts @ T[:3, :3].T + T[:3, 3]
            if is_symmetric(infos[obj_id]):
                return float(cKDTree(p_gt).query(p)[0].mean())
            return float(np.linalg.norm(p - p_gt, axis=1).mean())

        e0, e1 = add(Ts[0].double().numpy()), add(Ts[1].double().numpy())
        diam = float(infos[obj_id].diameter)
        drawn = draw_contours(img, [masks[0], masks[1]], [RED, GREEN], thickness=2)
        x0, y0, side = crop_box(masks[2])
        padded = cv2.copyMakeBorder(drawn, side, side, side, side, cv2.BORDER_CONSTANT, value=(128, 128, 128))
        tile = padded[y0 + side : y0 + 2 * side, x0 + side : x0 + 2 * side]
        tile = cv2.resize(tile, (args.tile, args.tile), interpolation=cv2.INTER_AREA)
        cap = np.full((36, args.tile, 3), 255, np.uint8)
        for row, text in enumerate(
            (f"obj {obj_id} ADD(-S)", f"{e0:.1f} -> {e1:.1f} mm ({e0 / diam:.2f} -> {e1 / diam:.2f} d)")
        ):
            cv2.putText(cap, text, (4, 14 + 16 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([tile, cap]))
    cols = 4
    rows = -(-len(tiles) // cols)
    th = args.tile + 36
    canvas = np.full((rows * th, cols * args.tile, 3), 255, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, cols)
        canvas[r * th : (r + 1) * th, c * args.tile : (c + 1) * args.tile] = t
    if args.title:
        head = np.full((28, canvas.shape[1], 3), 255, np.uint8)
        cv2.putText(head, args.title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        canvas = np.concatenate([head, canvas])
    save_png(args.out, canvas)
    print(f"wrote {args.out} ({len(tiles)} objects)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
