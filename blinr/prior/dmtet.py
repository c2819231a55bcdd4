"""Differentiable marching tetrahedra (DMTet), batched over objects, packed output.

SDF sign convention: negative inside. A tet with 1-3 inside corners emits 1 or 2 triangles whose
vertices lie on its sign-changing edges at the linear zero crossing
``v = (p_a * (-s_b) + p_b * s_a) / (s_a - s_b)``, so the vertices are differentiable with respect
to the SDF values and to the (deformed) grid positions. Edge vertices are numbered with a
cumulative sum over a crossing mask of the grid's precomputed unique edges (no ``torch.unique``).
Faces are oriented with outward normals.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from blinr.prior.tetgrid import TetGrid

# case = sum(inside_i << i); local edges (01, 02, 03, 12, 13, 23); -1 = no triangle
TRIANGLE_TABLE = [
    [-1, -1, -1, -1, -1, -1],
    [1, 0, 2, -1, -1, -1],
    [4, 0, 3, -1, -1, -1],
    [1, 4, 2, 1, 3, 4],
    [3, 1, 5, -1, -1, -1],
    [2, 3, 0, 2, 5, 3],
    [1, 4, 0, 1, 5, 4],
    [4, 2, 5, -1, -1, -1],
    [4, 5, 2, -1, -1, -1],
    [4, 1, 0, 4, 5, 1],
    [3, 2, 0, 3, 5, 2],
    [1, 3, 5, -1, -1, -1],
    [4, 1, 2, 4, 3, 1],
    [3, 0, 4, -1, -1, -1],
    [2, 0, 1, -1, -1, -1],
    [-1, -1, -1, -1, -1, -1],
]
NUM_TRIANGLES = [0, 1, 1, 2, 1, 2, 2, 1, 1, 2, 2, 1, 2, 1, 1, 0]


@dataclass
class PackedMesh:
    """Meshes of several objects in one set of tensors (docs/architecture.md)."""

    verts: torch.Tensor  # (V, 3)
    faces: torch.Tensor  # (F, 3) long, global indices
    vert_object: torch.Tensor  # (V,) long
    face_object: torch.Tensor  # (F,) long
    colors: torch.Tensor | None = None  # (V, 3) in [0, 1]
    num_objects: int = 1

    def object_mesh(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Vertices, faces (local indices) and colours of object ``i``."""
        vm = self.vert_object == i
        idx = torch.nonzero(vm).squeeze(1)
        remap = torch.full((len(self.verts),), -1, dtype=torch.long, device=self.verts.device)
        remap[idx] = torch.arange(len(idx), device=self.verts.device)
        f = remap[self.faces[self.face_object == i]]
        return self.verts[idx], f, None if self.colors is None else self.colors[idx]


class MarchingTets:
    """DMTet extraction on a fixed ``TetGrid`` (tables cached as tensors per device)."""

    def __init__(self, grid: TetGrid, device="cpu"):
        self.grid = grid
        self.to(device)

    def to(self, device):
        d = torch.device(device)
        self.device = d
        self.tets = torch.as_tensor(self.grid.tets, device=d)
        self.edges = torch.as_tensor(self.grid.edges, device=d)
        self.tet_edges = torch.as_tensor(self.grid.tet_edges, device=d)
        self.tri_table = torch.tensor(TRIANGLE_TABLE, dtype=torch.long, device=d)
        self.num_tri = torch.tensor(NUM_TRIANGLES, dtype=torch.long, device=d)
        self.powers = torch.tensor([1, 2, 4, 8], dtype=torch.long, device=d)
        return self

    def __call__(self, pos: torch.Tensor, sdf: torch.Tensor) -> PackedMesh:
        """``pos`` (B, V, 3) or (V, 3) grid positions, ``sdf`` (B, V) -> packed meshes of the B objects."""
        B, V = sdf.shape
        E = len(self.edges)
        with torch.no_grad():
            ins = (sdf < 0).to(torch.uint8)
            ins_v = ins.t().contiguous()  # (V, B): gathers of whole rows (column gathers of (B, V): ~4 x slower)
            corner = ins_v.index_select(0, self.tets.reshape(-1)).view(-1, 4, B)  # (T, 4, B)
            case = (corner[:, 0] + 2 * corner[:, 1] + 4 * corner[:, 2] + 8 * corner[:, 3]).t()  # (B, T)
            bi, ti = torch.nonzero((case > 0) & (case < 15), as_tuple=True)  # all-one-sign tets never get here
            ends = ins_v.index_select(0, self.edges.reshape(-1)).view(-1, 2, B)
            cross = (ends[:, 0] != ends[:, 1]).t()  # (B, E)
            vid = torch.cumsum(cross.reshape(-1), 0) - 1
            cb, ce = torch.nonzero(cross, as_tuple=True)
            ia = cb * V + self.edges[ce, 0]
            ib = cb * V + self.edges[ce, 1]
        if len(cb) == 0:
            z = sdf.reshape(-1)[:0].unsqueeze(1).expand(0, 3)
            zl = torch.zeros(0, dtype=torch.long, device=sdf.device)
            return PackedMesh(z, zl.new_zeros((0, 3)), zl, zl, None, B)
        flat_sdf = sdf.reshape(-1)
        sa, sb = flat_sdf.index_select(0, ia).unsqueeze(1), flat_sdf.index_select(0, ib).unsqueeze(1)
        if pos.dim() == 2:
            pa, pb = pos.index_select(0, ia - cb * V), pos.index_select(0, ib - cb * V)
        else:
            flat_pos = pos.reshape(-1, 3)
            pa, pb = flat_pos.index_select(0, ia), flat_pos.index_select(0, ib)
        verts = (pa * (-sb) + pb * sa) / (sa - sb)
        with torch.no_grad():
            c = case[bi, ti].long()
            n = self.num_tri[c]
            tbl = self.tri_table[c]  # (n, 6)
            gedge = self.tet_edges[ti] + bi.unsqueeze(1) * E  # (n, 6) keys into the flat crossing mask
            f1 = torch.gather(gedge, 1, tbl[:, :3])
            two = n == 2
            f2 = torch.gather(gedge[two], 1, tbl[two, 3:])
            faces = vid[torch.cat([f1, f2], 0)][:, [0, 2, 1]]  # the table winds inward for inside = sdf < 0
            face_object = torch.cat([bi, bi[two]], 0)
        return PackedMesh(verts, faces, cb, face_object, None, B)
