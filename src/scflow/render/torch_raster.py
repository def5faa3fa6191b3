"""Pure-PyTorch z-buffer rasteriser (CPU or CUDA tensors, no GL, no autograd).

Pass 1 enumerates, for every visible face, the pixel centres inside its screen bounding box, keeps those
inside the triangle (screen-space barycentrics), computes the perspective-correct camera z and resolves
visibility with one `scatter_reduce(amin)` on int64 keys `(float bits of z) << 32 | face id` (positive
float32 bit patterns sort like the floats). Pass 2 interpolates the attributes of the winning face at each
covered pixel. Sampling follows the library convention: pixel (i, j) is evaluated at u = j, v = i.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from .base import Light, MeshArrays, RenderOutput, check_batch, prepare_mesh

_SENTINEL = torch.iinfo(torch.int64).max
_MIN_Z = 1e-6  # faces with a vertex at or behind the camera plane cannot be projected; they are dropped


class TorchRenderer:
    """Renderer protocol on PyTorch tensors; `max_candidates` bounds pass-1 memory (~60 bytes each)."""

    def __init__(self, device: str | torch.device = "cpu", cull: bool = True, max_candidates: int = 1 << 21):
        self.device = torch.device(device)
        self.cull = cull
        self.max_candidates = int(max_candidates)
        self.meshes: dict[int, MeshArrays] = {}
        self._t: dict[int, dict[str, torch.Tensor]] = {}

    def add_mesh(self, obj_id: int, mesh, cull: bool | None = None) -> None:
        """Register `mesh` (scflow.mesh.Mesh or MeshArrays) under `obj_id`; closed meshes are culled."""
        m = mesh if isinstance(mesh, MeshArrays) else prepare_mesh(obj_id, mesh, None if self.cull else False)
        if cull is False:
            m = MeshArrays(m.vertices, m.faces, m.normals, m.colors, m.uv, m.texture, m.radius, 0)
        dev = self.device
        self.meshes[int(obj_id)] = m
        self._t[int(obj_id)] = {
            "v": torch.from_numpy(m.vertices).to(dev),
            "f": torch.from_numpy(m.faces).to(dev),
            "n": torch.from_numpy(m.normals).to(dev),
            "c": torch.from_numpy(m.colors).to(dev),
            "uv": torch.from_numpy(m.uv if m.uv is not None else np.zeros((len(m.vertices), 2), np.float32)).to(dev),
            "tex": None if m.texture is None else torch.from_numpy(m.texture).to(dev),
        }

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
        (xyz=False: no model-coordinate map, RenderOutput.xyz is None; normals=True: the shading normals)."""
        bt = check_batch(obj_ids, poses, K, size, light, self.meshes)
        H, W = bt.size
        B = len(bt.obj_ids)
        dev = self.device
        P, Kd = bt.poses.to(dev), bt.K.to(dev)
        near, far = bt.near.to(dev), bt.far.to(dev)
        packed = self._pack(bt.obj_ids, P, Kd)
        zbuf = torch.full((B * H * W,), _SENTINEL, dtype=torch.int64, device=dev)
        fp = _face_setup(packed, near, far, H, W)
        _rasterise(fp, zbuf, H, W, near, far, self.max_candidates)
        return self._shade(bt, packed, fp, zbuf, P, xyz, normals)

    def _pack(self, ids: list[int], P: torch.Tensor, K: torch.Tensor) -> dict[str, torch.Tensor]:
        """Concatenate the B meshes: camera-frame vertices, projections and faces with global indices."""
        xc, uv, faces, fitem, vitem, orient = [], [], [], [], [], []
        off = 0
        for b, o in enumerate(ids):
            m = self._t[o]
            x = m["v"] @ P[b, :3, :3].T + P[b, :3, 3]
            xc.append(x)
            p = x @ K[b].T
            uv.append(p[:, :2] / p[:, 2:3])
            faces.append(m["f"] + off)
            nf, nv = len(m["f"]), len(m["v"])
            fitem.append(torch.full((nf,), b, dtype=torch.int64, device=self.device))
            vitem.append(torch.full((nv,), b, dtype=torch.int64, device=self.device))
            orient.append(torch.full((nf,), self.meshes[o].cull, dtype=torch.int8, device=self.device))
            off += nv
        return {
            "xc": torch.cat(xc),
            "uv": torch.cat(uv),
            "faces": torch.cat(faces),
            "fitem": torch.cat(fitem),
            "vitem": torch.cat(vitem),
            "orient": torch.cat(orient),
        }

    def _shade(self, bt, packed, fp, zbuf, P, want_xyz: bool = True, want_normals: bool = False) -> RenderOutput:
        """Pass 2: interpolate model xyz, normals, colour / uv of the winning face at every covered pixel."""
        H, W = bt.size
        B = len(bt.obj_ids)
        dev = self.device
        rgb = torch.zeros(B * H * W, 3, device=dev)
        depth = torch.zeros(B * H * W, device=dev)
        xyz = torch.zeros(B * H * W, 3, device=dev) if want_xyz else None
        nrm = torch.zeros(B * H * W, 3, device=dev) if want_normals else None
        pix = torch.nonzero(zbuf != _SENTINEL).squeeze(1)
        if len(pix):
            key = zbuf[pix]
            face = (key & 0xFFFFFFFF).long()
            z = (key >> 32).to(torch.int32).view(torch.float32)
            item = pix // (H * W)
            rem = pix % (H * W)
            l0, l1, l2 = _barycentrics(fp, face, (rem % W).float(), (rem // W).float())
            vi = fp["faces"][face]  # (P,3) global vertex ids
            izv = fp["inv_z"][face]
            # perspective-correct weights: screen weights / z_k, renormalised by the pixel's depth
            w = torch.stack([l0 * izv[:, 0], l1 * izv[:, 1], l2 * izv[:, 2]], 1) * z[:, None]
            attrs = self._vertex_attrs(bt.obj_ids)
            interp = {k: (a[vi] * w[:, :, None]).sum(1) for k, a in attrs.items()}
            n = torch.einsum("pij,pj->pi", P[item, :3, :3], interp["n"])
            n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
            ld, amb, dif = bt.light_dir.to(dev), bt.ambient.to(dev), bt.diffuse.to(dev)
            ndl = (n * ld[item]).sum(1).clamp_min(0.0)
            col = interp["c"]
            self._apply_textures(bt.obj_ids, item, interp["uv"], col)
            rgb[pix] = (col * (amb[item] + dif[item] * ndl)[:, None]).clamp(0.0, 1.0)
            depth[pix] = z
            if want_xyz:
                xyz[pix] = interp["v"]
            if want_normals:
                nrm[pix] = n
        depth = depth.view(B, H, W)
        return RenderOutput(
            rgb.view(B, H, W, 3),
            depth,
            depth > 0,
            None if xyz is None else xyz.view(B, H, W, 3),
            None if nrm is None else nrm.view(B, H, W, 3),
        )

    def _vertex_attrs(self, ids: list[int]) -> dict[str, torch.Tensor]:
        return {k: torch.cat([self._t[o][k] for o in ids]) for k in ("v", "n", "c", "uv")}

    def _apply_textures(self, ids, item, uv, col) -> None:
        """Overwrite `col` (P,3) in place with bilinear texture samples for pixels of textured meshes."""
        item_obj = torch.tensor(ids, device=self.device)
        for o in set(ids):
            tex = self._t[o]["tex"]
            if tex is None:
                continue
            sel = torch.nonzero(item_obj[item] == o).squeeze(1)
            if len(sel):
                col[sel] = sample_bilinear_repeat(tex, uv[sel])


def sample_bilinear_repeat(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Sample texture (Ht,Wt,3) at OBJ uv (P,2) (v=0 bottom row) like GL LINEAR + REPEAT -> (P,3)."""
    Ht, Wt = tex.shape[:2]
    x = uv[:, 0] * Wt - 0.5
    y = (1.0 - uv[:, 1]) * Ht - 0.5
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
    x0, y0 = x0f.long() % Wt, y0f.long() % Ht
    x1, y1 = (x0 + 1) % Wt, (y0 + 1) % Ht
    top = tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx
    bot = tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _face_setup(packed, near, far, H: int, W: int) -> dict[str, torch.Tensor]:
    """Per-face screen setup for the faces that can produce pixels (front-facing where culled, in front of
    the camera, bounding box overlapping the image): canonical edges, 1/z, pixel bbox."""
    faces, uv, xc = packed["faces"], packed["uv"], packed["xc"]
    a, b, c = xc[faces[:, 0]], xc[faces[:, 1]], xc[faces[:, 2]]
    za, zb, zc = a[:, 2], b[:, 2], c[:, 2]
    keep = (za > _MIN_Z) & (zb > _MIN_Z) & (zc > _MIN_Z)
    item = packed["fitem"]
    zmax = torch.maximum(torch.maximum(za, zb), zc)
    zmin = torch.minimum(torch.minimum(za, zb), zc)
    keep &= (zmax >= near[item]) & (zmin <= far[item])
    pa, pb, pc = uv[faces[:, 0]], uv[faces[:, 1]], uv[faces[:, 2]]
    lo = torch.minimum(torch.minimum(pa, pb), pc)
    hi = torch.maximum(torch.maximum(pa, pb), pc)
    x0 = torch.ceil(lo[:, 0]).clamp(0, W)
    y0 = torch.ceil(lo[:, 1]).clamp(0, H)
    x1 = torch.floor(hi[:, 0]).clamp(-1, W - 1)
    y1 = torch.floor(hi[:, 1]).clamp(-1, H - 1)
    e1, e2 = pb - pa, pc - pa
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # cull on the screen-space winding as GL does (outward faces have det < 0 with v pointing down)
    o = packed["orient"].to(det.dtype)
    keep &= (o == 0) | (o * det < 0)
    keep &= (x1 >= x0) & (y1 >= y0) & (det != 0) & torch.isfinite(det) & torch.isfinite(lo).all(1)
    keep &= torch.isfinite(hi).all(1)
    idx = torch.nonzero(keep).squeeze(1)
    f, fdet = faces[idx], det[idx]
    # edge k is opposite vertex k; each edge is evaluated from its lexicographically smaller end point so
    # that the two faces sharing it compute bit-identical (negated) values: no cracks between faces
    start = torch.stack([uv[f[:, 1]], uv[f[:, 2]], uv[f[:, 0]]], 1)  # (F,3,2)
    end = torch.stack([uv[f[:, 2]], uv[f[:, 0]], uv[f[:, 1]]], 1)
    swap = (start[..., 0] > end[..., 0]) | ((start[..., 0] == end[..., 0]) & (start[..., 1] > end[..., 1]))
    p0 = torch.where(swap[..., None], end, start)
    d = torch.where(swap[..., None], start - end, end - start)
    sign = torch.where(swap, -1.0, 1.0) * torch.sign(fdet)[:, None]
    za, zb, zc = za[idx], zb[idx], zc[idx]
    return {
        "faces": f,
        "item": item[idx],
        "p0": p0,
        "d": d,
        "sign": sign,
        "inv_z": torch.stack([1.0 / za, 1.0 / zb, 1.0 / zc], 1),
        "x0": x0[idx].long(),
        "y0": y0[idx].long(),
        "bw": (x1[idx] - x0[idx] + 1).long(),
        "bh": (y1[idx] - y0[idx] + 1).long(),
    }


def _edges(fp, face, px, py) -> torch.Tensor:
    """(P,3) edge functions of pixel centres (px, py) in faces `face`, >= 0 inside, each proportional to
    the screen-space barycentric weight of the opposite vertex."""
    p0, d, sg = fp["p0"][face], fp["d"][face], fp["sign"][face]
    return sg * (d[..., 0] * (py[:, None] - p0[..., 1]) - d[..., 1] * (px[:, None] - p0[..., 0]))


def _barycentrics(fp, face, px, py):
    """Screen-space barycentrics (l0, l1, l2) of pixel centres (px, py) in faces `face`."""
    e = _edges(fp, face, px, py)
    e = e / e.sum(1, keepdim=True)
    return e[:, 0], e[:, 1], e[:, 2]


def _rasterise(fp, zbuf, H: int, W: int, near, far, max_candidates: int) -> None:
    """Pass 1: scatter min keys (z bits << 32 | face) of all covered pixel centres into zbuf (B*H*W,)."""
    counts = fp["bw"] * fp["bh"]
    nf = len(counts)
    if nf == 0:
        return
    ends = torch.cumsum(counts, 0)
    # face chunks whose candidate counts stay under max_candidates (a single huge face is its own chunk)
    bounds = [0]
    while bounds[-1] < nf:
        start = bounds[-1]
        base = int(ends[start - 1]) if start > 0 else 0
        nxt = int(torch.searchsorted(ends, torch.tensor(base + max_candidates, device=ends.device), right=True))
        bounds.append(min(nf, max(nxt, start + 1)))
    for s, e in zip(bounds[:-1], bounds[1:]):
        cnt = counts[s:e]
        m = int(cnt.sum())
        if m == 0:
            continue
        face = torch.repeat_interleave(torch.arange(s, e, device=cnt.device), cnt, output_size=m)
        first = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(m, device=cnt.device) - torch.repeat_interleave(first, cnt, output_size=m)
        bw = fp["bw"][face]
        px = fp["x0"][face] + local % bw
        py = fp["y0"][face] + local // bw
        e = _edges(fp, face, px.float(), py.float())
        inside = (e >= 0).all(1)
        inv = (e * fp["inv_z"][face]).sum(1) / e.sum(1)
        z = 1.0 / inv
        item = fp["item"][face]
        inside &= (inv > 0) & (z >= near[item]) & (z <= far[item])
        sel = torch.nonzero(inside).squeeze(1)
        if len(sel) == 0:
            continue
        zbits = z[sel].view(torch.int32).long()
        key = (zbits << 32) | face[sel]
        pix = item[sel] * (H * W) + py[sel] * W + px[sel]
        zbuf.scatter_reduce_(0, pix, key, reduce="amin", include_self=True)
