"""moderngl + headless EGL renderer (Mesa llvmpipe on CPU machines).

One render() call draws its B items into B viewports stacked in one tall float32 framebuffer with one
render target (rgb + linear camera z), plus model xyz and / or the shading normals when asked (the polish's
light fit, scflow.shading), and reads each target back once.
The pipeline never asks for xyz (it back-projects depth); one target is 1.1-1.4x faster on llvmpipe
(benchmarks/results/render_speed.md). The projection comes straight from K without a y flip, so GL
window row r is image row r and window x = u + 0.5 (pixel centres at integer u, v); outward faces are
then wound clockwise in window space. Back faces are culled only for closed meshes (open meshes show
their insides).

Fork safety: no GL context exists until the first render(), so a renderer can be built in a parent
process and used in forked DataLoader workers, as long as the parent itself never rendered.
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from typing import Sequence

import numpy as np
import torch

from ..errors import RenderError
from .base import Light, MeshArrays, RenderOutput, check_batch, prepare_mesh

_VERTEX = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform mat3 K;
uniform vec2 size;     // (W, H) of one tile
uniform vec2 nearfar;
in vec3 in_pos;
in vec3 in_norm;
in vec3 in_col;
in vec2 in_uv;
in mat3 in_corners;    // the three corners of this vertex's face (model frame), same for all three
out vec3 v_n;
out vec3 v_col;
out vec2 v_uv;
flat out vec3 v_u;     // corner pixel coordinates and 1/z, for exact per-pixel barycentrics
flat out vec3 v_v;
flat out vec3 v_iz;
flat out mat3 v_corners;
void main() {
    vec3 xc = R * in_pos + t;
    vec3 p = K * xc;                       // (u z, v z, z)
    float z = xc.z, n = nearfar.x, f = nearfar.y;
    // window x = u + 0.5, window y = v + 0.5 (no flip): ndc = 2 (u + 0.5) / W - 1, times w = z
    gl_Position = vec4(2.0 * (p.x + 0.5 * z) / size.x - z,
                       2.0 * (p.y + 0.5 * z) / size.y - z,
                       z * (f + n) / (f - n) - 2.0 * f * n / (f - n),
                       z);
    for (int k = 0; k < 3; k++) {
        vec3 q = K * (R * in_corners[k] + t);
        v_u[k] = q.x / q.z;
        v_v[k] = q.y / q.z;
        v_iz[k] = 1.0 / q.z;
    }
    v_corners = in_corners;
    v_n = R * in_norm;
    v_col = in_col;
    v_uv = in_uv;
}
"""

_FRAGMENT = """
uniform sampler2D tex;
uniform int use_tex;
uniform vec3 light_dir;
uniform float ambient;
uniform float diffuse;
uniform vec2 tile_origin; // window position of this tile's pixel (0, 0) corner
in vec3 v_n;
in vec3 v_col;
in vec2 v_uv;
flat in vec3 v_u;
flat in vec3 v_v;
flat in vec3 v_iz;
flat in mat3 v_corners;
layout(location = 0) out vec4 out_rgbz;
#ifdef WITH_XYZ
layout(location = 1) out vec4 out_xyz;
#endif
#ifdef WITH_NORMALS
layout(location = NORMALS_LOC) out vec4 out_normal;
#endif
void main() {
    // textures are uploaded top row first at t = 0, OBJ v = 0 is the bottom row
    vec3 c = use_tex == 1 ? texture(tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb : v_col;
    vec3 n = normalize(v_n);
    float s = ambient + diffuse * max(dot(n, light_dir), 0.0);
    // depth and xyz from barycentrics of the exact pixel centre: interpolated varyings lose precision
    // with the distance from the window origin (llvmpipe), and fragments that the rasteriser's snapped
    // vertices place just outside the exact triangle are clamped onto it instead of extrapolating
    vec2 p = gl_FragCoord.xy - 0.5 - tile_origin;
    vec3 du = vec3(v_u.y, v_u.z, v_u.x) - p.x, dv = vec3(v_v.y, v_v.z, v_v.x) - p.y;  // b-p, c-p, a-p
    vec3 e = vec3(du.x * dv.y - dv.x * du.y, du.y * dv.z - dv.y * du.z, du.z * dv.x - dv.z * du.x);
    e = e / (e.x + e.y + e.z);
    e = max(e, 0.0);
    e = e / (e.x + e.y + e.z);
    vec3 w = e * v_iz;
    float z = 1.0 / (w.x + w.y + w.z);
    out_rgbz = vec4(clamp(c * s, 0.0, 1.0), z);
#ifdef WITH_XYZ
    out_xyz = vec4(v_corners * (w * z), 1.0);
#endif
#ifdef WITH_NORMALS
    out_normal = vec4(n, 0.0);
#endif
}
"""

# pid of the process where this module first created an EGL context: a forked child of that process
# hangs when it initialises EGL again (even after the parent released its context), so it gets a
# RenderError instead
_EGL_PID: list[int] = []

MAX_TILE_PIXELS = 1 << 21  # pixels per framebuffer (~75 MB of targets); larger batches are chunked
_FBO_CACHE = 4


def create_egl_context():
    """A standalone moderngl context on headless EGL; retries with EGL_PLATFORM=surfaceless (Mesa)."""
    try:
        import moderngl
    except ImportError as e:  # pragma: no cover - moderngl is a dependency
        raise RenderError(f"moderngl is not importable ({e}); use backend='torch'") from None
    if _EGL_PID and _EGL_PID[0] != os.getpid():
        raise RenderError(
            f"process {_EGL_PID[0]} created an EGL context before forking this process {os.getpid()}; a new "
            "context here would hang: render only in the workers, or use the 'spawn' start method"
        )
    err = None
    for platform in (None, "surfaceless"):
        if platform is not None:
            if os.environ.get("EGL_PLATFORM") == platform:
                break
            os.environ["EGL_PLATFORM"] = platform
        try:
            ctx = moderngl.create_standalone_context(backend="egl", require=330)
            _EGL_PID[:] = [os.getpid()]
            return ctx
        except Exception as e:  # glcontext raises plain Exceptions
            err = e
    raise RenderError(
        f"cannot create a headless EGL OpenGL 3.3 context ({err}); install libegl1 libgl1-mesa-dri "
        "libegl-mesa0, or use backend='torch'"
    )


class GLRenderer:
    """Renderer protocol on moderngl/EGL; outputs are moved to `device` (float32 torch tensors)."""

    def __init__(self, device: str | torch.device = "cpu", cull: bool = True, fallback_to_torch: bool = False):
        self.device = torch.device(device)
        self.cull = cull
        self.fallback_to_torch = fallback_to_torch
        self.meshes: dict[int, MeshArrays] = {}
        self._ctx = None
        self._ctx_pid: int | None = None
        self._progs: dict[tuple[bool, bool], object] = {}
        self._dummy_tex = None
        self._gpu: dict[int, tuple] = {}
        self._fbos: OrderedDict = OrderedDict()
        self._fallback = None
        self._max_dim = 0

    def add_mesh(self, obj_id: int, mesh, cull: bool | None = None) -> None:
        """Register `mesh` (scflow.mesh.Mesh or MeshArrays); uploaded to GL at the next render()."""
        m = mesh if isinstance(mesh, MeshArrays) else prepare_mesh(obj_id, mesh, None if self.cull else False)
        if cull is False:
            m = MeshArrays(m.vertices, m.faces, m.normals, m.colors, m.uv, m.texture, m.radius, 0)
        self.meshes[int(obj_id)] = m
        old = self._gpu.pop(int(obj_id), None)
        if old is not None and self._ctx is not None:
            with self._ctx:
                vbo, vaos, tex = old
                for res in (vbo, *vaos.values(), tex):
                    if res is not None and res is not self._dummy_tex:
                        res.release()
        if self._fallback is not None:
            self._fallback.add_mesh(obj_id, m)

    # -- context and resources -------------------------------------------------------------------
    def _context(self):
        if self._ctx is not None:
            if self._ctx_pid != os.getpid():
                raise RenderError(
                    f"this GLRenderer's context was created in process {self._ctx_pid} before a fork; "
                    "render only in the workers (or use the 'spawn' start method)"
                )
            return self._ctx
        import moderngl

        ctx = create_egl_context()
        self._ctx, self._ctx_pid = ctx, os.getpid()
        self._progs.clear()  # programs belong to a context: a new one compiles its own
        self._dummy_tex = ctx.texture((1, 1), 3, data=np.zeros(3, np.float32).tobytes(), dtype="f4")
        vp = ctx.info.get("GL_MAX_VIEWPORT_DIMS", (16384, 16384))
        self._max_dim = int(min(min(vp), ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 16384)))
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.cull_face = "back"
        return ctx

    def _program(self, targets: tuple[bool, bool]):
        """The shader program with / without the (xyz, normals) targets, compiled on first use: most processes
        only ever draw the plain one."""
        if targets not in self._progs:
            with_xyz, with_normals = targets
            head = "#version 330\n" + ("#define WITH_XYZ\n" if with_xyz else "")
            if with_normals:
                head += f"#define WITH_NORMALS\n#define NORMALS_LOC {1 + int(with_xyz)}\n"
            prog = self._ctx.program(vertex_shader=_VERTEX, fragment_shader=head + _FRAGMENT)
            prog["tex"].value = 0
            self._progs[targets] = prog
        return self._progs[targets]

    def _mesh_gpu(self, obj_id: int, targets: tuple[bool, bool]):
        """-> (vbo, vao of the program with/without the (xyz, normals) targets, texture)."""
        if obj_id not in self._gpu:
            self._upload(obj_id)
        vbo, vaos, tex = self._gpu[obj_id]
        if targets not in vaos:
            vaos[targets] = self._ctx.vertex_array(
                self._program(targets),
                [(vbo, "3f 3f 3f 2f 9f", "in_pos", "in_norm", "in_col", "in_uv", "in_corners")],
            )
        return vbo, vaos[targets], tex

    def _upload(self, obj_id: int) -> None:
        """Vertex buffer and texture of a mesh, once per context; its vertex arrays come per program."""
        m, ctx = self.meshes[obj_id], self._ctx
        uv = m.uv if m.uv is not None else np.zeros((len(m.vertices), 2), np.float32)
        per_vertex = np.concatenate([m.vertices, m.normals, m.colors, uv], axis=1).astype(np.float32)
        # one vertex per face corner, so that every face carries its own corners (flat)
        corners = np.repeat(m.vertices[m.faces].reshape(-1, 1, 9), 3, axis=1)
        data = np.concatenate([per_vertex[m.faces], corners], axis=2)
        vbo = ctx.buffer(np.ascontiguousarray(data, dtype=np.float32).tobytes())
        tex = self._dummy_tex
        if m.texture is not None:
            th, tw = m.texture.shape[:2]
            tex = ctx.texture((tw, th), 3, data=m.texture.tobytes(), dtype="f4")
            import moderngl

            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = True
        self._gpu[obj_id] = (vbo, {}, tex)

    def _framebuffer(self, H: int, W: int, tiles: int, targets: int):
        key = (H, W, tiles, targets)
        if key in self._fbos:
            self._fbos.move_to_end(key)
            return self._fbos[key]
        ctx = self._ctx
        size = (W, H * tiles)
        rbs = [ctx.renderbuffer(size, components=4, dtype="f4") for _ in range(targets)]
        depth = ctx.depth_renderbuffer(size)
        fbo = ctx.framebuffer(color_attachments=rbs, depth_attachment=depth)
        self._fbos[key] = (fbo, rbs, depth)
        while len(self._fbos) > _FBO_CACHE:
            _, old = self._fbos.popitem(last=False)
            for res in (old[0], *old[1], old[2]):
                res.release()
        return self._fbos[key]

    def _tiles_per_chunk(self, H: int, W: int) -> int:
        if H > self._max_dim or W > self._max_dim:
            raise RenderError(f"render size {(H, W)} exceeds the GL maximum framebuffer size {self._max_dim}")
        return max(1, min(self._max_dim // H, MAX_TILE_PIXELS // (H * W)))

    # -- rendering ---------------------------------------------------------------------------------
    @torch.no_grad()
    def render(
        self,
        obj_ids: Sequence[int],
        poses: torch.Tensor,
        K: torch.Tensor,
        size: tuple[int, int],
        light: Light | list[Light] | None = None,
        xyz: bool = True,
        normals: bool = False,
    ) -> RenderOutput:
        """Render B items (obj_ids[b], poses[b] (4,4), K[b] (3,3)) at size (H, W) -> RenderOutput
        (xyz=False: no model-coordinate target, RenderOutput.xyz is None; normals=True: one more target, the
        shading normals)."""
        if self._fallback is not None:
            return self._fallback.render(obj_ids, poses, K, size, light, xyz, normals)
        bt = check_batch(obj_ids, poses, K, size, light, self.meshes)
        try:
            self._context()
        except RenderError as e:
            if not self.fallback_to_torch:
                raise
            warnings.warn(f"{e}; falling back to the PyTorch rasteriser", RuntimeWarning, stacklevel=2)
            from .torch_raster import TorchRenderer

            self._fallback = TorchRenderer(device=self.device, cull=self.cull)
            for o, m in self.meshes.items():
                self._fallback.add_mesh(o, m)
            return self._fallback.render(obj_ids, poses, K, size, light, xyz, normals)
        H, W = bt.size
        B = len(bt.obj_ids)
        per = self._tiles_per_chunk(H, W)
        chunks = []
        # Several GL renderers may live in one process (refine, then evaluate VSD): make ours current,
        # or the draw calls land in whichever context was current last.
        with self._ctx:
            for s in range(0, B, per):
                chunks.append(self._render_chunk(bt, range(s, min(B, s + per)), (xyz, normals)))

        def target(k: int) -> np.ndarray:
            return (np.concatenate([c[k] for c in chunks]) if len(chunks) > 1 else chunks[0][k]).reshape(B, H, W, 4)

        a = target(0)
        # split the targets in numpy: small single-threaded copies beat torch's thread pool here
        depth = np.ascontiguousarray(a[..., 3])
        out = [np.ascontiguousarray(a[..., :3]), depth, depth > 0]
        for k in range(1, 1 + int(xyz) + int(normals)):
            out.append(np.ascontiguousarray(target(k)[..., :3]))
        t = [torch.from_numpy(v).to(self.device) for v in out]
        return RenderOutput(
            rgb=t[0], depth=t[1], mask=t[2], xyz=t[3] if xyz else None, normals=t[-1] if normals else None
        )

    def _render_chunk(self, bt, items: range, targets: tuple[bool, bool]) -> list[np.ndarray]:
        """Draw `items` into tiles 0..n-1 of one framebuffer; -> [rgbz, then xyz and / or normals where
        `targets` (with_xyz, with_normals) asks] arrays (n*H, W, 4)."""
        import moderngl

        ctx, prog = self._ctx, self._program(targets)
        H, W = bt.size
        n = len(items)
        tiles = 1 << (n - 1).bit_length()  # power-of-two sizes keep the framebuffer cache small
        count = 1 + sum(targets)
        fbo = self._framebuffer(H, W, tiles, count)[0]
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        P = bt.poses.numpy()
        Kn = bt.K.numpy()
        prog["size"].value = (float(W), float(H))
        for k, b in enumerate(items):
            obj = bt.obj_ids[b]
            vbo, vao, tex = self._mesh_gpu(obj, targets)
            ctx.viewport = (0, k * H, W, H)
            prog["R"].write(np.ascontiguousarray(P[b, :3, :3].T).tobytes())  # GLSL mat3 is column-major
            prog["t"].write(np.ascontiguousarray(P[b, :3, 3]).tobytes())
            prog["K"].write(np.ascontiguousarray(Kn[b].T).tobytes())
            prog["tile_origin"].value = (0.0, float(k * H))
            prog["nearfar"].value = (float(bt.near[b]), float(bt.far[b]))
            prog["light_dir"].write(bt.light_dir[b].numpy().tobytes())
            prog["ambient"].value = float(bt.ambient[b])
            prog["diffuse"].value = float(bt.diffuse[b])
            prog["use_tex"].value = int(tex is not self._dummy_tex)
            tex.use(location=0)
            orient = self.meshes[obj].cull
            if orient == 0:
                ctx.disable(moderngl.CULL_FACE)
            else:
                ctx.enable(moderngl.CULL_FACE)
                ctx.front_face = "cw" if orient > 0 else "ccw"
            vao.render(moderngl.TRIANGLES)
        out = []
        for att in range(count):
            buf = np.empty((n * H, W, 4), np.float32)
            fbo.read_into(buf, viewport=(0, 0, W, n * H), components=4, attachment=att, dtype="f4")
            out.append(buf)
        return out

    def release(self) -> None:
        """Free all GL resources (the context too); a later render() creates a new context."""
        if self._ctx is None or self._ctx_pid != os.getpid():
            return
        self._gpu.clear()
        self._fbos.clear()
        self._progs.clear()
        self._ctx.release()
        self._ctx = None
