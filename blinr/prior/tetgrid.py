"""A tetrahedral grid generated in code: each cube of an axis-aligned lattice split into 6 tets (Kuhn).

The 6 tets of a cube follow the 6 monotone paths from corner (0,0,0) to (1,1,1), one per
permutation of the axes; the odd permutations come out negatively oriented and get two vertices
swapped, so every tet has positive volume. Unique edges and the tet -> edge table are computed once
(no ``torch.unique`` at generation time).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


@dataclass
class TetGrid:
    verts: np.ndarray  # (V, 3) float32 lattice points
    tets: np.ndarray  # (T, 4) int64, positively oriented
    edges: np.ndarray  # (E, 2) int64 unique edges, edges[:, 0] < edges[:, 1]
    tet_edges: np.ndarray  # (T, 6) int64 index into edges, local order (01, 02, 03, 12, 13, 23)
    boundary: np.ndarray  # (V,) bool, on the box surface
    cells: tuple  # (nx, ny, nz)
    lo: np.ndarray
    hi: np.ndarray

    @property
    def cell_size(self) -> np.ndarray:
        return (self.hi - self.lo) / np.asarray(self.cells)


LOCAL_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def unique_edges(tets: np.ndarray, num_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """The unique edges (E, 2) of the tets (a < b, sorted) and the tet -> edge table (T, 6) (:data:`LOCAL_EDGES`
    order)."""
    all_edges = np.sort(tets[:, LOCAL_EDGES].reshape(-1, 2), axis=1)
    ukey, inverse = np.unique(all_edges[:, 0] * num_verts + all_edges[:, 1], return_inverse=True)
    return np.stack([ukey // num_verts, ukey % num_verts], 1), inverse.reshape(-1, 6)


def kuhn_tet_grid(cells=(40, 20, 20), lo=(-0.5, -0.25, -0.25), hi=(0.5, 0.25, 0.25)) -> TetGrid:
    """Tet grid over the box ``[lo, hi]`` with ``cells`` cubes per axis (6 tets per cube)."""
    nx, ny, nz = (int(c) for c in cells)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    axes = [np.linspace(lo[i], hi[i], n + 1) for i, n in enumerate((nx, ny, nz))]
    verts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    strides = np.array([(ny + 1) * (nz + 1), nz + 1, 1])
    ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    base = (np.stack([ci, cj, ck], -1).reshape(-1, 3) * strides).sum(1)
    tets = []
    for perm in itertools.permutations(range(3)):
        off = np.zeros(3, np.int64)
        corners = [0]
        for ax in perm:
            off[ax] += 1
            corners.append(int((off * strides).sum()))
        tets.append(base[:, None] + np.asarray(corners)[None])
    tets = np.concatenate(tets, 0).astype(np.int64)
    p = verts[tets]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    neg = vol < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    edges, tet_edges = unique_edges(tets, len(verts))
    eps = 1e-9
    boundary = np.any((np.abs(verts - lo) < eps) | (np.abs(verts - hi) < eps), axis=1)
    return TetGrid(verts.astype(np.float32), tets, edges, tet_edges, boundary, (nx, ny, nz), lo, hi)
