"""Plane ground truth for meshes: connected coplanar face regions above an area threshold are planes, the rest is
non-plane; exact planes, connectivity, tolerances and orientation handling."""

import numpy as np
import pytest

from seqplanes.synth.planar import face_normals_areas, planar_regions


def box(lo, hi, split=1):
    """A closed box, each face a ``split x split`` grid of quads (outward windings)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V, T = [], []
    for axis in range(3):
        for side in (0, 1):
            u, v = [a for a in range(3) if a != axis]
            g = np.linspace(0, 1, split + 1)
            base = len(V)
            for j in g:
                for i in g:
                    p = np.zeros(3)
                    p[axis] = side
                    p[u], p[v] = i, j
                    V.append(lo + (hi - lo) * p)
            for j in range(split):
                for i in range(split):
                    a = base + j * (split + 1) + i
                    q = (a, a + 1, a + split + 2, a + split + 1)
                    flip = (side == 0) != (axis == 1)  # outward orientation of this face
                    T += [(q[0], q[2], q[1]), (q[0], q[3], q[2])] if flip else [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
    return np.asarray(V), np.asarray(T)


def test_box_faces_are_planes():
    V, T = box((0, 0, 0), (1.0, 0.5, 0.8), split=3)  # each face 18 triangles, sharing vertices inside the face
    r = planar_regions(V, T)
    assert r.count == 6 and (r.labels >= 0).all()
    assert np.allclose(sorted(r.areas), sorted([0.5 * 0.8] * 2 + [1.0 * 0.8] * 2 + [1.0 * 0.5] * 2))
    n, _ = face_normals_areas(V, T)
    centre = V.mean(axis=0)
    for k in range(6):
        sel = r.labels == k
        assert sel.sum() == 18
        # every vertex of the region lies on its plane, whose normal is the outward one
        assert np.abs(V[T[sel]] @ r.normals[k] - r.offsets[k]).max() < 1e-12
        assert (V[T[sel]].mean(axis=(0, 1)) - centre) @ r.normals[k] > 0
        assert np.allclose(n[sel], r.normals[k])
    assert np.all(np.diff(r.areas) <= 0)  # numbered by decreasing area


def test_coplanar_but_disjoint_faces_stay_apart():
    # two table legs side by side: their fronts are coplanar, but not connected
    A = box((0, 0, 0), (0.1, 0.1, 0.7))
    B = box((0.5, 0, 0), (0.6, 0.1, 0.7))
    V = np.concatenate([A[0], B[0]])
    T = np.concatenate([A[1], B[1] + len(A[0])])
    r = planar_regions(V, T, min_area=0.01)
    fronts = [k for k in range(r.count) if np.allclose(r.normals[k], [0, -1, 0])]
    assert len(fronts) == 2 and np.allclose(r.offsets[fronts], 0.0)


def test_small_regions_and_curved_surfaces_are_non_plane():
    V, T = box((0, 0, 0), (0.1, 0.1, 0.1))  # faces of 0.01 m^2 < 0.02
    assert planar_regions(V, T).count == 0 and (planar_regions(V, T).labels == -1).all()
    assert planar_regions(V, T, min_area=0.005).count == 6
    # a finely tessellated sphere of radius 0.5: neighbouring facets differ by more than 2 degrees
    az, el = np.meshgrid(np.linspace(0, 2 * np.pi, 40, endpoint=False), np.linspace(0.1, np.pi - 0.1, 20))
    P = 0.5 * np.stack([np.sin(el) * np.cos(az), np.sin(el) * np.sin(az), np.cos(el)], -1).reshape(-1, 3)
    idx = np.arange(40 * 20).reshape(20, 40)
    tris = []
    for j in range(19):
        for i in range(40):
            a, b, c, d = idx[j, i], idx[j, (i + 1) % 40], idx[j + 1, (i + 1) % 40], idx[j + 1, i]
            tris += [(a, b, c), (a, c, d)]
    assert planar_regions(P, np.asarray(tris)).count == 0


def test_offset_tolerance_and_no_chaining():
    # a 2 x 1 m sheet bent by 2 mm along its middle is two planes; by 0.1 mm it is one
    for bend, expected in ((0.002, 2), (0.0001, 1)):
        V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, bend], [2, 1, bend]], float)
        T = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
        assert planar_regions(V, T, angle_tol_deg=5.0).count == expected
    # a gently curving strip (0.1 degree between neighbours) does not chain into one plane
    x = np.linspace(0, 2, 41)
    z = 0.02 * (x - 1) ** 2
    V = np.concatenate([np.c_[x, np.zeros_like(x), z], np.c_[x, np.ones_like(x), z]])
    n = len(x)
    T = np.asarray([(k, k + 1, n + k + 1) for k in range(n - 1)] + [(k, n + k + 1, n + k) for k in range(n - 1)])
    r = planar_regions(V, T)
    for k in range(r.count):
        sel = r.labels == k
        assert np.abs(V[T[sel]] @ r.normals[k] - r.offsets[k]).max() <= 3e-4


def test_double_sided_and_flipped_faces_are_one_region():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    T = np.array([[0, 1, 2], [0, 3, 2], [0, 2, 1]])  # the second wound the other way, the third a back face
    r = planar_regions(V, T)
    assert r.count == 1 and (r.labels == 0).all() and np.isclose(r.areas[0], 1.5)


def test_welding_joins_duplicated_vertices():
    # two triangles of one quad with their own copies of the shared vertices (as OBJ groups often are)
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    T = np.array([[0, 1, 2], [3, 4, 5]])
    assert planar_regions(V, T, min_area=0.9).count == 1
    assert planar_regions(V, T, min_area=0.9, weld=1e-12).count == 1  # still identical positions


def test_bad_input_and_empty_mesh():
    with pytest.raises(ValueError, match="vertices"):
        planar_regions(np.zeros((3, 2)), np.zeros((1, 3), int))
    r = planar_regions(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert r.count == 0 and r.labels.shape == (0,)
    # degenerate triangles are non-plane
    r = planar_regions(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]]), min_area=0.0)
    assert r.count == 0 and r.labels.tolist() == [-1]
