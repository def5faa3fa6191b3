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
        vertices=(tm.vertices * scale).astype(np.float32),
        faces=tm.faces.astype(np.int64),
        normals=tm.vertex_normals.astype(np.float32),
        uv=tm.visual.uv.astype(np.float32),
        texture=tex,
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
        "size": size,
        "batch": B,
        "xyz": xyz,
        "runs": runs,
        "median_s_per_call": med,
        "renders_per_s": B / med,
        "foreground_fraction": float(out.mask.float().mean()),
    }


_FLOOR_VS = """#version 330
uniform mat3 R; uniform vec3 t; uniform mat3 K; uniform vec2 size;
in vec3 in_pos;
void main() { vec3 xc = R * in_pos + t; vec3 p = K * xc;
  gl_Position = vec4(2.0 * (p.x + 0.5 * xc.z) / size.x - xc.z, 2.0 * (p.y + 0.5 * xc.z) / size.y - xc.z,
                     0.5 * xc.z, xc.z); }"""
_FLOOR_FS = """#version 330
layout(location = 0) out vec4 out_rgbz;
void main() { out_rgbz = vec4(1.0); }"""


def gl_floor(r, B: int, size: int, runs: int) -> dict:
    """The llvmpipe floor: the same triangles, viewports and framebuffer as GLRenderer, drawn with a
    minimal shader pair (no texture, shading or exact depth) and no readback -> draws/s. What the
    real shaders can at best approach on this CPU."""
    import moderngl

    T, K = inputs(B, size)
    r.render([1] * B, T, K, (size, size), xyz=False)  # context, mesh upload, framebuffer
    ctx = r._ctx
    with ctx:
        prog = ctx.program(vertex_shader=_FLOOR_VS, fragment_shader=_FLOOR_FS)
        vbo = r._mesh_gpu(1, False)[0]
        vao = ctx.vertex_array(prog, [(vbo, "3f 3x4 3x4 2x4 9x4", "in_pos")])
        fbo = r._framebuffer(size, size, 1 << (B - 1).bit_length(), 1)[0]
        prog["size"].value = (float(size), float(size))
        prog["K"].write(np.ascontiguousarray(K[0].numpy().T).tobytes())

        def draw():
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            for k in range(B):
                ctx.viewport = (0, k * size, size, size)
                prog["R"].write(np.ascontiguousarray(T[k, :3, :3].numpy().T).tobytes())
                prog["t"].write(np.ascontiguousarray(T[k, :3, 3].numpy()).tobytes())
                vao.render(moderngl.TRIANGLES)
            ctx.finish()

        draw()
        secs = []
        for _ in range(runs):
            t0 = time.perf_counter()
            draw()
            secs.append(time.perf_counter() - t0)
        vao.release()
        prog.release()
    med = statistics.median(secs)
    return {"size": size, "batch": B, "runs": runs, "median_s_per_call": med, "draws_per_s": B / med}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="3 timed runs of the torch backend")
    ap.add_argument("--backends", default="gl,torch")
    args = ap.parse_args(argv)
    mesh = soccerball()
    rows, gl_info, floor = [], None, []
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
                    print(
                        f"{be:6s} {size}x{size} batch {B:2d} xyz {xyz!s:5s}: {row['renders_per_s']:8.1f} renders/s",
                        flush=True,
                    )
        if be == "gl":
            gl_info = r._ctx.info.get("GL_RENDERER")
            floor = [gl_floor(r, B, size, runs) for size in (256, 128) for B in (1, 16)]
            for f in floor:
                print(
                    f"gl floor {f['size']}x{f['size']} batch {f['batch']:2d}: {f['draws_per_s']:8.1f} draws/s",
                    flush=True,
                )
    import moderngl

    meta = {
        **describe(),
        "moderngl": moderngl.__version__,
        "gl_renderer": gl_info,
        "mesh": {"name": mesh.name, "faces": int(len(mesh.faces))},
    }
    OUT.mkdir(parents=True, exist_ok=True)
    write_json_atomic(OUT / "render_speed.json", {"meta": meta, "results": rows, "gl_floor": floor})
    lines = [
        "# Render speed (renders/s, median of timed runs after warm-up)",
        "",
        f"CPU: {meta['cpu']} ({meta['cpu_count']} cores, torch threads {meta['torch_threads']}); "
        f"torch {meta['torch']}; moderngl {meta['moderngl']} on {gl_info}; load average at the end "
        f"{json.dumps(meta['load_average'])}.",
        f"Mesh: {mesh.name}, {len(mesh.faces)} faces, UV texture; closed, so back faces are culled.",
        "",
        "Outputs: `rgb+depth` is what training, refinement, synthesis and evaluation ask for "
        "(`render(..., xyz=False)`); `+xyz` adds the model-coordinate map.",
        "",
        "| backend | size | batch | outputs | renders/s | ms/call | foreground |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['backend']} | {row['size']}x{row['size']} | {row['batch']} | "
            f"{'rgb+depth+xyz' if row['xyz'] else 'rgb+depth'} | {row['renders_per_s']:.1f} "
            f"| {1000 * row['median_s_per_call']:.2f} | {row['foreground_fraction']:.2f} |"
        )
    if floor:
        lines += [
            "",
            "GL floor on this machine: the same triangles, viewports and framebuffer drawn with a minimal "
            "shader pair (no texture, shading or exact depth, no readback), i.e. what llvmpipe itself costs:",
            "",
            "| size | batch | draws/s |",
            "|---|---|---|",
            *[f"| {f['size']}x{f['size']} | {f['batch']} | {f['draws_per_s']:.1f} |" for f in floor],
        ]
    write_text_atomic(OUT / "render_speed.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
