"""Renders per second of both backends on a ~10k-face textured mesh (pybullet_data soccerball.obj).

    python benchmarks/render_speed.py [--runs 7] [--quick]

The ball is scaled to 100 mm and placed so that it fills the crop as an SCFlow crop does (box side =
1.1 x the projected object); every item gets its own random rotation. Reported: median renders/s over
the timed runs after one warm-up call, for 256x256 and 128x128 at batch 1 and 16. Writes
benchmarks/results/render_speed.json and .md (atomically).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from scflow.hardware import describe
from scflow.io_utils import write_json_atomic, write_text_atomic
from scflow.mesh import Mesh
from scflow.render import create_renderer

OUT = Path(__file__).resolve().parent / "results"


def soccerball() -> Mesh:
    import pybullet_data
    import trimesh

    tm = trimesh.load(os.path.join(pybullet_data.getDataPath(), "soccerball.obj"), force="mesh", process=False)
    scale = 100.0 / float((tm.bounds[1] - tm.bounds[0]).max())
    tex = np.asarray(tm.visual.material.image.convert("RGB"))
    return Mesh(
        vertices=(tm.vertices * scale).astype(np.float32), faces=tm.faces.astype(np.int64),
        normals=tm.vertex_normals.astype(np.float32), uv=tm.visual.uv.astype(np.float32), texture=tex,
        name="soccerball",
    )


def inputs(B: int, size: int, seed: int = 0):
    """Poses (B,4,4) at 500 mm with random rotations, K (B,3,3) whose crop fits the 100 mm ball x 1.1."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(B, random_state=seed).as_matrix()
    T = np.tile(np.eye(4), (B, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, (0.0, 0.0, 500.0)
    f = size / 1.1 * 500.0 / 100.0
    c = (size - 1) / 2.0
    K = np.array([[f, 0, c], [0, f, c], [0, 0, 1]])
    return torch.tensor(T, dtype=torch.float32), torch.tensor(K, dtype=torch.float32).expand(B, 3, 3)


def time_config(r, B: int, size: int, runs: int, xyz: bool) -> dict:
    T, K = inputs(B, size)
    ids = [1] * B
    out = r.render(ids, T, K, (size, size), xyz=xyz)  # warm-up: context, uploads, framebuffers
    secs = []
    for _ in range(runs):
        t0 = time.perf_counter()
        r.render(ids, T, K, (size, size), xyz=xyz)
        secs.append(time.perf_counter() - t0)
    med = statistics.median(secs)
    return {
        "size": size, "batch": B, "xyz": xyz, "runs": runs, "median_s_per_call": med,
        "renders_per_s": B / med, "foreground_fraction": float(out.mask.float().mean()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="3 timed runs of the torch backend")
    ap.add_argument("--backends", default="gl,torch")
    args = ap.parse_args(argv)
    mesh = soccerball()
    rows, gl_info = [], None
    for be in args.backends.split(","):
        r = create_renderer(be)
        r.add_mesh(1, mesh)
        runs = 3 if (args.quick and be == "torch") else args.runs
        for size in (256, 128):
            for B in (1, 16):
                # xyz=False is what the pipeline asks for (rgb + depth); xyz=True adds the model-xyz target
                for xyz in (False, True):
                    row = {"backend": be, "culling": bool(r.meshes[1].cull), **time_config(r, B, size, runs, xyz)}
                    rows.append(row)
                    print(f"{be:6s} {size}x{size} batch {B:2d} xyz {xyz!s:5s}: {row['renders_per_s']:8.1f} "
                          "renders/s", flush=True)
        if be == "gl":
            gl_info = r._ctx.info.get("GL_RENDERER")
    import moderngl

    meta = {**describe(), "moderngl": moderngl.__version__, "gl_renderer": gl_info,
            "mesh": {"name": mesh.name, "faces": int(len(mesh.faces))}}
    OUT.mkdir(parents=True, exist_ok=True)
    write_json_atomic(OUT / "render_speed.json", {"meta": meta, "results": rows})
    lines = [
        "# Render speed (renders/s, median of timed runs after warm-up)", "",
        f"CPU: {meta['cpu']} ({meta['cpu_count']} cores, torch threads {meta['torch_threads']}); "
        f"torch {meta['torch']}; moderngl {meta['moderngl']} on {gl_info}; load average at the end "
        f"{json.dumps(meta['load_average'])}.",
        f"Mesh: {mesh.name}, {len(mesh.faces)} faces, UV texture; closed, so back faces are culled.", "",
        "Outputs: `rgb+depth` is what training, refinement, synthesis and evaluation ask for "
        "(`render(..., xyz=False)`); `+xyz` adds the model-coordinate map.", "",
        "| backend | size | batch | outputs | renders/s | ms/call | foreground |", "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['backend']} | {row['size']}x{row['size']} | {row['batch']} | "
            f"{'rgb+depth+xyz' if row['xyz'] else 'rgb+depth'} | {row['renders_per_s']:.1f} "
            f"| {1000 * row['median_s_per_call']:.2f} | {row['foreground_fraction']:.2f} |"
        )
    write_text_atomic(OUT / "render_speed.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
