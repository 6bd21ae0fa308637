"""Plane ground truth for triangle meshes: faces clustered into connected coplanar regions (normal and offset
tolerances); regions above an area threshold become planes, the rest is non-plane, as the ScanNet plane
annotations fit planes to meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components


@dataclass(frozen=True)
class PlanarRegions:
    """Per-triangle region labels and one plane per region (frame of the mesh given).

    Region ``r``'s triangles have ``labels == r``; ``-1`` marks non-plane triangles (in no region of at least
    ``min_area``). Every vertex of a region lies within ``offset_tol`` of its plane ``normals[r] . X = offsets[r]``;
    ``normals[r]`` is the outward normal (counter-clockwise winding) of the region's largest triangle. Regions are
    numbered by decreasing area.
    """

    labels: np.ndarray  # [T] int64
    normals: np.ndarray  # [R, 3] float64 unit
    offsets: np.ndarray  # [R] float64
    areas: np.ndarray  # [R] float64 square metres

    @property
    def count(self) -> int:
        return len(self.areas)


def face_normals_areas(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals ``[T, 3]`` (zeros for degenerate triangles) and areas ``[T]``."""
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    c = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    n2 = np.linalg.norm(c, axis=1)
    normals = np.where(n2[:, None] > 1e-15, c / np.maximum(n2, 1e-300)[:, None], 0.0)
    return normals, 0.5 * n2


def _vertex_adjacency(mesh: trimesh.Trimesh) -> sp.csr_matrix:
    """Faces sharing at least one (welded) vertex: ``[T, T]`` sparse pattern."""
    F = mesh.faces
    nT = len(F)
    inc = sp.csr_matrix((np.ones(3 * nT, np.int8), (np.repeat(np.arange(nT), 3), F.reshape(-1))),
                        shape=(nT, len(mesh.vertices)))
    adj = (inc @ inc.T).tocsr()
    adj.setdiag(0)
    adj.eliminate_zeros()
    return adj


def planar_regions(vertices: np.ndarray, triangles: np.ndarray, *, angle_tol_deg: float = 2.0,
                   offset_tol: float = 3e-4, min_area: float = 0.02, weld: float = 1e-5) -> PlanarRegions:
    """Connected coplanar regions of a triangle mesh (``vertices [V, 3]`` metres, ``triangles [T, 3]``).

    Two faces sharing a vertex (after welding vertices closer than ``weld``) are compatible when their normals
    are within ``angle_tol_deg`` (either orientation, so double-sided and inconsistently wound faces of one flat
    part stay one region) and each one's vertices lie within ``offset_tol`` of the other's plane. Connected
    groups of compatible faces smaller than ``min_area`` square metres are non-plane (label -1, like degenerate
    triangles); larger ones are grown again from their largest face, a face joining only when its three vertices
    lie within ``offset_tol`` of that seed's plane (so slowly curving surfaces do not chain into one "plane").
    """
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or T.ndim != 2 or T.shape[1] != 3:
        raise ValueError(f"planar_regions needs vertices [V, 3] and triangles [T, 3], got {V.shape} and {T.shape}")
    nT = len(T)
    normals, areas = face_normals_areas(V, T)
    empty = PlanarRegions(np.full(nT, -1, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    if nT == 0:
        return empty
    mesh = trimesh.Trimesh(V, T, process=False)
    mesh.merge_vertices(digits_vertex=max(0, int(round(-np.log10(weld)))), merge_tex=True, merge_norm=True)
    adj = sp.triu(_vertex_adjacency(mesh), k=1).tocoo()
    i, j = adj.row.astype(np.int64), adj.col.astype(np.int64)
    valid = areas > 1e-12
    cos_tol = float(np.cos(np.radians(angle_tol_deg)))
    d = np.einsum("ij,ij->i", normals, V[T[:, 0]])  # each face's plane offset
    ok = valid[i] & valid[j] & (np.abs(np.einsum("ij,ij->i", normals[i], normals[j])) >= cos_tol)
    i, j = i[ok], j[ok]
    dev_j = np.abs(np.einsum("ekc,ec->ek", V[T[j]], normals[i]) - d[i, None]).max(axis=1)
    dev_i = np.abs(np.einsum("ekc,ec->ek", V[T[i]], normals[j]) - d[j, None]).max(axis=1)
    ok = (dev_i <= offset_tol) & (dev_j <= offset_tol)
    i, j = i[ok], j[ok]
    graph = sp.csr_matrix((np.ones(len(i), np.int8), (i, j)), shape=(nT, nT))
    graph = (graph + graph.T).tocsr()
    _, comp = connected_components(graph, directed=False)
    comp_area = np.bincount(comp, weights=np.where(valid, areas, 0.0))
    big = np.flatnonzero(comp_area >= min_area)
    if big.size == 0:
        return empty
    indptr, indices = graph.indptr, graph.indices
    state = np.where(valid & np.isin(comp, big), 0, -1)  # 0 to visit, -1 non-plane, >= 1 region id + 1
    region_normals, region_offsets, region_areas = [], [], []
    cand = np.flatnonzero(state == 0)
    for seed in cand[np.argsort(-areas[cand], kind="stable")]:
        if state[seed] != 0:
            continue
        n0 = normals[seed]
        d0 = float(d[seed])
        members = [seed]
        state[seed] = -2  # in the current region
        k = 0
        while k < len(members):
            f = members[k]
            k += 1
            nb = indices[indptr[f]:indptr[f + 1]]
            nb = nb[state[nb] == 0]
            if nb.size == 0:
                continue
            nb = nb[np.abs(V[T[nb]] @ n0 - d0).max(axis=1) <= offset_tol]
            state[nb] = -2
            members.extend(nb.tolist())
        members = np.asarray(members)
        a = float(areas[members].sum())
        if a >= min_area:
            state[members] = len(region_areas) + 1
            region_normals.append(n0)
            region_offsets.append(d0)
            region_areas.append(a)
        else:
            state[members] = -1
    if not region_areas:
        return empty
    order = np.argsort(-np.asarray(region_areas), kind="stable")
    remap = np.empty(len(order), np.int64)
    remap[order] = np.arange(len(order))
    labels = np.where(state >= 1, remap[np.maximum(state, 1) - 1], -1)
    return PlanarRegions(labels=labels, normals=np.asarray(region_normals)[order],
                         offsets=np.asarray(region_offsets)[order], areas=np.asarray(region_areas)[order])
