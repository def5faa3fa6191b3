"""BOP rows through a `Refiner`: `refine_estimates` refines the BOP19 `PoseEstimate` rows of a split, image
by image in batches, and reports per-image times (what `scflow refine` and the benchmarks run).

pipeline: BOP data -> (crop -> render -> network -> pose -> polish: `scflow.refine.Refiner`) -> **rows** ->
results CSV
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from scflow.errors import InputError

if TYPE_CHECKING:
    from scflow.refine import Refiner


def refine_estimates(
    refiner: "Refiner",
    split,
    estimates: list,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
    images_per_call: int | None = None,
    where: str = "init",
    keep_iterations: bool = False,
):
    """Refine BOP19 `PoseEstimate` rows of a `BopSplit` (only rgb/ and scene_camera.json are read).

    Rows are grouped by image and several images are refined in one `Refiner.refine` call (up to about
    `refiner.batch_size` instances). Returns (refined list in input order, summary dict). Each output row
    keeps its input score; `time` is the image's refinement time in seconds: the sum of its instances'
    shares of the wall time (crop, render, network, checks; not image loading), identical for all rows of
    an image. Unusable rows are passed through unchanged and reported through `warn`, one line each, as
    are trained ids whose mesh diameter does not match the checkpoint (`Refiner.check_objects`);
    summary["novel_objects"] lists the ids the checkpoint was not trained on.
    keep_iterations: also return summary["iter_poses"] {row: (iters*cycles,4,4) numpy} and
    summary["confidence"] {row: float}."""
    from tqdm import tqdm

    warn = warn or (lambda msg: tqdm.write(msg, file=sys.stderr))
    by_image: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(i)
    novel = refiner.check_objects([e.obj_id for e in estimates], warn=warn)
    keys = list(by_image)
    scenes = set(split.scene_ids)
    known = {s: set(split.image_ids(s)) for s in sorted({k[0] for k in keys}) if s in scenes}
    for s, im in keys:
        if im not in known.get(s, ()):
            raise InputError(f"{where}: row {by_image[(s, im)][0] + 1}", f"scene {s} image {im} is not in the split")
    out = list(estimates)
    image_time: dict[tuple[int, int], float] = {}
    n_pass, stage = 0, {"setup": 0.0, "check": 0.0, "crop": 0.0, "render": 0.0, "network": 0.0, "polish": 0.0}
    iter_poses: dict[int, np.ndarray] = {}
    confidence: dict[int, float] = {}
    per_call = images_per_call or max(1, refiner.batch_size)
    bar = tqdm(total=len(estimates), unit="obj", desc="refine", disable=not progress, dynamic_ncols=True)
    try:
        gi = 0
        while gi < len(keys):
            group, n = [], 0
            while gi < len(keys) and (not group or n + len(by_image[keys[gi]]) <= per_call):
                group.append(keys[gi])
                n += len(by_image[keys[gi]])
                gi += 1
            imgs, Ks, rows, img_idx = [], [], [], []
            for j, (s, im) in enumerate(group):
                imgs.append(split.rgb(s, im))
                Ks.append(np.asarray(split.camera(s, im)[0], dtype=np.float64))
                rows += by_image[(s, im)]
                img_idx += [j] * len(by_image[(s, im)])
            T = np.tile(np.eye(4), (len(rows), 1, 1))
            for k, r in enumerate(rows):
                T[k, :3, :3] = np.asarray(estimates[r].R, dtype=np.float64).reshape(3, 3)
                T[k, :3, 3] = np.asarray(estimates[r].t, dtype=np.float64).reshape(3)
            res = refiner.refine(imgs, np.stack(Ks), [estimates[r].obj_id for r in rows], T, img_idx)
            for key in stage:
                stage[key] += res.timings.get(key, 0.0)
            for k, r in enumerate(rows):
                key = group[img_idx[k]]
                if keep_iterations:
                    iter_poses[r] = torch.stack([p[k] for p in res.iter_poses]).numpy()
                    confidence[r] = float(res.confidence[k])
                image_time[key] = image_time.get(key, 0.0) + float(res.instance_time[k])
                if res.reasons[k] is not None:
                    n_pass += 1
                    e = estimates[r]
                    warn(
                        f"warning: {where}: row {r + 1} (scene {e.scene_id}, image {e.im_id}, obj {e.obj_id}): "
                        f"passed through unchanged: {res.reasons[k]}"
                    )
                else:
                    Tk = res.poses[k].numpy()
                    out[r] = replace(estimates[r], R=Tk[:3, :3].copy(), t=Tk[:3, 3].copy())
            bar.update(len(rows))
    finally:
        bar.close()
    for key, idxs in by_image.items():
        for r in idxs:
            out[r] = replace(out[r], time=image_time.get(key, 0.0))
    summary = {
        "instances": len(estimates),
        "images": len(by_image),
        "refined": len(estimates) - n_pass,
        "passed_through": n_pass,
        "seconds": sum(image_time.values()),
        "stages_s": stage,
        "ms_per_object": 1000.0 * sum(image_time.values()) / max(1, len(estimates) - n_pass),
        "novel_objects": novel,
    }
    if keep_iterations:
        summary["iter_poses"], summary["confidence"] = iter_poses, confidence
    return out, summary
