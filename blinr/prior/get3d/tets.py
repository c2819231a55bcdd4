"""GET3D's tetrahedral grid and its marching tetrahedra, batched.

The grid: GET3D reads ``data/tets/<tet_res>_compress.npz`` (Quartet meshes of the unit cube: ``vertices``,
``tets``) from its checkout and normalises it to a zero-centred box of side ``dmtet_scale``
(:func:`load_tet_file`). blinr ships none of those files: they come from the user's GET3D checkout, or a Kuhn
grid of the same box is made in code (:func:`kuhn_grid`; about the same vertex count as Quartet's grid of
twice the resolution, so ``tet_res`` 90 -> 45 cells per side, ~97 k vertices).

The extraction (:class:`GET3DMarchingTets`) is GET3D's ``marching_tets`` for every object at once: occupancy
``sdf > 0`` (GET3D's sign: positive inside), one vertex per sign-changing edge at
``(p_a (-s_b) + p_b s_a) / (s_a - s_b)``, numbered in the lexicographic order of the sorted edge (GET3D's
``torch.unique``), faces in GET3D's order (the tets with one triangle, then those with two) and winding
(its ``[0, 2, 1]`` swap: outward normals on positively oriented tets). Edges are found once per grid, so
nothing runs ``torch.unique`` per call.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

# GET3D's case table is blinr's (case = sum(occupied_i << i); local edges 01, 02, 03, 12, 13, 23)
from blinr.prior.dmtet import MarchingTets
from blinr.prior.tetgrid import kuhn_tet_grid, unique_edges


@dataclass
class Get3dTetGrid:
    verts: np.ndarray  # (V, 3) float32, normalised as GET3D does (zero-centred, longest side = scale)
    tets: np.ndarray  # (T, 4) int64
    edges: np.ndarray  # (E, 2) int64, a < b, lexicographically sorted
    tet_edges: np.ndarray  # (T, 6) int64 into edges
    center_index: int  # GET3D's get_center_boundary_index
    boundary_indices: np.ndarray  # (K,) int64
    source: str  # where it came from (a file path or "kuhn:N")

    @property
    def num_verts(self) -> int:
        return len(self.verts)


def normalise_vertices(verts: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """GET3D's DMTetGeometry: centre the grid, divide by its longest side, times ``scale`` (float32 math)."""
    v = torch.from_numpy(np.asarray(verts)).float()
    vmax, vmin = v.max(dim=0)[0], v.min(dim=0)[0]
    length = (vmax - vmin).max()
    mid = (vmax + vmin) / 2.0
    return (((v - mid.unsqueeze(0)) / length) * scale).numpy()


def make_grid(verts: np.ndarray, tets: np.ndarray, scale: float = 1.0, source: str = "") -> Get3dTetGrid:
    verts = normalise_vertices(verts, scale)
    tets = np.asarray(tets, dtype=np.int64)
    edges, tet_edges = unique_edges(tets, len(verts))
    vt = torch.from_numpy(verts)
    center = int(torch.argmin(torch.sum(vt**2, dim=-1)))
    boundary = ((vt == vt.max()) | (vt == vt.min())).float().sum(-1)
    boundary_idx = torch.nonzero(boundary).squeeze(-1).numpy()
    return Get3dTetGrid(verts.astype(np.float32), tets, edges, tet_edges, center, boundary_idx, source)


def load_tet_file(path: str | Path, scale: float = 1.0) -> Get3dTetGrid:
    """A GET3D tets file (``vertices`` (V, 3), ``tets`` (T, 4)), normalised like GET3D's DMTetGeometry."""
    path = Path(path)
    with np.load(path) as z:
        missing = {"vertices", "tets"} - set(z.files)
        if missing:
            raise ValueError(f"{path}: not a GET3D tets file (arrays {sorted(missing)} missing; has {z.files})")
        verts, tets = z["vertices"], z["tets"]
    if verts.ndim != 2 or verts.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"{path}: vertices must be (V, 3) and tets (T, 4), got {verts.shape} and {tets.shape}")
    if tets.min() < 0 or tets.max() >= len(verts):
        raise ValueError(f"{path}: tet index out of range [0, {len(verts)})")
    return make_grid(verts, tets, scale, source=str(path))


def kuhn_grid(cells: int | tuple[int, int, int], scale: float = 1.0) -> Get3dTetGrid:
    """A Kuhn grid (6 tets per cube) of the cube, made in code; ``cells`` per side (or per GET3D axis)."""
    c = (cells,) * 3 if isinstance(cells, int) else tuple(int(x) for x in cells)
    g = kuhn_tet_grid(c, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    return make_grid(g.verts, g.tets, scale, source=f"kuhn:{'x'.join(map(str, c))}")


class GET3DMarchingTets(MarchingTets):
    """DMTet extraction on a fixed :class:`Get3dTetGrid` (blinr's tables and edge bookkeeping; GET3D's sign,
    vertex order and face order)."""

    def __call__(self, pos: torch.Tensor, sdf: torch.Tensor):
        """``pos`` (B, V, 3) deformed grid, ``sdf`` (B, V) (positive inside) -> verts (N, 3), faces (F, 3) with
        global indices, vert_object (N,), face_object (F,); per object, GET3D's vertex and face order."""
        B, V = sdf.shape
        E = len(self.edges)
        with torch.no_grad():
            occ = (sdf > 0).to(torch.uint8)
            t = self.tets
            case = occ[:, t[:, 0]] + 2 * occ[:, t[:, 1]] + 4 * occ[:, t[:, 2]] + 8 * occ[:, t[:, 3]]  # (B, T)
            bi, ti = torch.nonzero((case > 0) & (case < 15), as_tuple=True)  # row-major: object, then tet
            cross = occ[:, self.edges[:, 0]] != occ[:, self.edges[:, 1]]  # (B, E)
            vid = torch.cumsum(cross.reshape(-1), 0) - 1
            cb, ce = torch.nonzero(cross, as_tuple=True)
            ia = cb * V + self.edges[ce, 0]
            ib = cb * V + self.edges[ce, 1]
        flat_sdf = sdf.reshape(-1)
        sa, sb = flat_sdf.index_select(0, ia).unsqueeze(1), flat_sdf.index_select(0, ib).unsqueeze(1)
        flat_pos = pos.reshape(-1, 3)
        pa, pb = flat_pos.index_select(0, ia), flat_pos.index_select(0, ib)
        verts = (pa * (-sb) + pb * sa) / (sa - sb)
        with torch.no_grad():
            c = case[bi, ti].long()
            two = self.num_tri[c] == 2
            order = torch.argsort(bi * 2 + two.long(), stable=True)  # per object: one-triangle tets, then two
            bi, ti, c, two = bi[order], ti[order], c[order], two[order]
            gedge = self.tet_edges[ti] + bi.unsqueeze(1) * E  # (n, 6)
            tri = torch.gather(gedge, 1, self.tri_table[c].clamp(min=0)).view(-1, 2, 3)
            keep = torch.stack([torch.ones_like(two), two], 1)  # (n, 2)
            faces = vid[tri[keep]][:, [0, 2, 1]]
            face_object = bi.unsqueeze(1).expand(-1, 2)[keep]
        return verts, faces, cb, face_object
