"""A surface through a reconstruction's points, for drawing: one triangulation for all frames.

`surface_faces` triangulates a reference shape once (the frames put in one pose by rigid fits,
then averaged), so that a viewer animates the same faces with each frame's points. The points
are a sample of a surface with no connectivity, so the triangulation is 2.5D: the points are
flattened onto a plane or a sphere where they do not overlap, triangulated there by Delaunay,
and the triangles that span gaps are dropped:

- planar: the reference projected onto its two principal axes (a face, a sheet);
- radial: the directions from the reference's centroid, triangulated on the unit sphere (their
  convex hull, which is their spherical Delaunay triangulation), for a surface that every ray
  from the centroid crosses once (a shoe, a torso seen all around, a face cap).

Both are made (radial only if the reference is not flat) and the one with the shorter median
edge is kept: a projection that folds the surface onto itself (a torso's front and back on its
frontal plane) joins points far apart and lengthens its edges. Then the triangles that span
gaps (an edge longer than `GAP_FACTOR` times the median edge length) or are slivers (lower than
`THIN` times their longest edge) are dropped.
"""

from __future__ import annotations

import numpy as np

from ..errors import SkelError

#: A triangle with an edge longer than this times the median edge spans a gap (see
#: `surface_faces`).
GAP_FACTOR = 2.5
#: A triangle lower than this times its longest edge is a sliver.
THIN = 0.1
_FLAT = 1e-6   # smallest / largest singular value of the centred reference below which it is flat


def surface_faces(points, *, gap_factor: float = GAP_FACTOR) -> np.ndarray:
    """Triangles through the points of a reconstruction, the same for all its frames.

    Parameters
    ----------
    points : array_like of shape (F, P, 3) or (P, 3)
        The shape of each frame (mm, any frame: each frame is fitted rigidly onto the one with
        the most points first), NaN where a point is unseen.
    gap_factor : float
        Triangles with an edge longer than ``gap_factor`` times the median edge length (over
        the distinct edges of the triangulation, on the reference shape) are dropped. The
        points of a reconstruction sample a surface evenly, so the edges between neighbours
        are about one spacing long (a square grid's sides 1, its diagonals 1.41); a triangle
        across a hole, a concavity, the open end of a tube or the outline of a sheet (the long,
        thin triangles Delaunay adds along the convex hull in the plane) has an edge of several
        spacings. One rule on the longest edge removes them. 2.5 keeps the triangles where a
        shoe's upper meets its sole (up to 2.2 median edges on the synthetic shoe). Slivers,
        triangles lower than `THIN` (0.1) times their longest edge, go too: Delaunay joins
        nearly collinear points along the outline of a sheet with them (on the synthetic
        shoe, torso and face no other triangle is lower than 0.1).

    Returns
    -------
    faces : ndarray of shape (T, 3), int64
        Indices into the P points, each row counter-clockwise seen from outside (radial: from
        away from the centroid; planar: from the side the sheet bulges towards), starting at
        its smallest index, the rows sorted. Points never seen are in no face; fewer than 3
        seen points, or all on a line, give no faces.

    Notes
    -----
    The reference shape is the mean of the frames, each first fitted rigidly onto the frame
    with the most points (`skel.geometry.fit_rigid`, twice: onto that frame, then onto the
    mean); a frame with fewer than 3 seen points in common with it is left out. So the faces
    are the same whatever rigid motion each frame has (exactly so up to Delaunay's arbitrary
    choice among cocircular points, such as a square's two diagonals, which the same input
    always resolves the same way; the projected coordinates are rounded to 1e-9 of the
    shape's size so that a moved copy gives the same input).

    Limits: the surface is a 2.5D sheet. It is right where the reference is a height field over
    its principal plane, or star-shaped from its centroid (every ray from the centroid crosses
    it once). Elsewhere, e.g. a body with a deep fold, an arm beside a torso, or a U seen from
    its open side, triangles join points across the fold (those longer than the gap rule are
    dropped, leaving holes). The open ends of a tube (a torso's neck and waist) may keep a rim
    of triangles reaching part way across them, a closed object's surface may keep a hole
    where its points are sparse, and nothing is smoothed or filled: a surface is only as fine
    as its points.
    """
    shapes = _checked(points, "points")
    if not (np.isfinite(gap_factor) and gap_factor > 1.0):
        raise SkelError(f"expected a number above 1, got {gap_factor!r}", field="gap_factor")
    reference = _reference(shapes)
    seen = np.flatnonzero(np.isfinite(reference[:, 0]))
    if len(seen) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    ref = reference[seen]
    centred = ref - ref.mean(axis=0)
    axes, sizes = _principal_axes(centred)
    if sizes[1] <= _FLAT * sizes[0]:
        return np.zeros((0, 3), dtype=np.int64)   # all on a line (or one point)
    candidates = [_planar(centred, axes)]
    if sizes[2] > _FLAT * sizes[0]:
        radial = _radial(centred)
        if radial is not None:
            candidates.append(radial)
    lengths = [np.median(_edge_lengths(centred, tri)[1]) if len(tri) else np.inf
               for tri in candidates]
    tri = candidates[int(np.argmin(lengths))]
    if not len(tri):
        return np.zeros((0, 3), dtype=np.int64)
    longest, edges = _edge_lengths(centred, tri)
    a, b, c = (centred[tri[:, k]] for k in range(3))
    height = np.linalg.norm(np.cross(b - a, c - a), axis=1) / np.maximum(longest, 1e-300)
    keep = (longest <= gap_factor * np.median(edges)) & (height >= THIN * longest)
    faces = seen[tri[keep]].astype(np.int64)
    # A canonical order (Qhull's depends on the coordinates): each row from its smallest index,
    # which keeps its orientation, then the rows sorted.
    faces = np.take_along_axis(faces, (np.argmin(faces, axis=1)[:, None] + np.arange(3)) % 3,
                               axis=1)
    return faces[np.lexsort(faces.T[::-1])]


def _checked(points, field: str) -> np.ndarray:
    try:
        shapes = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise SkelError(f"expected numbers, got {type(points).__name__}", field=field) from None
    if shapes.ndim == 2:
        shapes = shapes[None]
    if shapes.ndim != 3 or shapes.shape[-1] != 3 or 0 in shapes.shape:
        raise SkelError(f"expected points of shape (F, P, 3) or (P, 3), got "
                        f"{np.shape(points)}", field=field)
    if np.isinf(shapes).any():
        raise SkelError("expected finite coordinates, or NaN where a point is unseen; found "
                        "an infinite value", field=field)
    return shapes


def _reference(shapes: np.ndarray) -> np.ndarray:
    """One shape (P, 3): the frames fitted rigidly onto the fullest frame, then their mean,
    twice; NaN for a point seen in no fitted frame."""
    counts = np.isfinite(shapes[..., 0]).sum(axis=1)
    reference = shapes[int(np.argmax(counts))]
    if len(shapes) == 1:
        return reference
    for _ in range(2):
        from ..geometry import fit_rigid     # imports scipy, which the add-on may lack

        T, _ = fit_rigid(shapes, reference)
        placed = np.einsum("fij,fpj->fpi", T[:, :3, :3], shapes) + T[:, None, :3, 3]
        placed = placed[np.isfinite(T[:, 0, 0])]
        seen = np.isfinite(placed[..., 0])
        n = seen.sum(axis=0)
        total = np.where(seen[..., None], placed, 0.0).sum(axis=0)
        mean = np.full_like(reference, np.nan)
        mean[n > 0] = total[n > 0] / n[n > 0, None]
        reference = mean
    return reference


def _principal_axes(centred: np.ndarray):
    """Rows: the principal axes of at least 3 points, largest first, the first two signed so
    that the first point with a clear coordinate along each has a positive one (a convention
    that moves with the points), the third their cross product; and the singular values."""
    _, sizes, axes = np.linalg.svd(centred, full_matrices=False)
    coords = centred @ axes.T
    for i in range(2):
        clear = np.flatnonzero(np.abs(coords[:, i]) > 1e-6 * sizes[0])
        if len(clear) and coords[clear[0], i] < 0:
            axes[i] = -axes[i]
    axes[2] = np.cross(axes[0], axes[1])
    return axes, sizes


def _planar(centred: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Delaunay triangles of the projection on the first two principal axes, counter-clockwise
    about the third, that axis pointing to the side the sheet bulges towards."""
    uv = centred @ axes[:2].T
    # On a lattice of 1e-9 of the size: a moved copy gives exactly the same input.
    uv = np.round(uv / (1e-9 * float(np.abs(uv).max())))
    # scipy here, not at the top: the add-on imports this module where scipy may be missing
    from scipy.spatial import Delaunay, QhullError

    try:
        # QJ: joggled input (with Qhull's fixed seed), so that cocircular points (a grid) give
        # triangles and never a flat one; the slivers it may add on a straight outline go by
        # the thinness rule.
        tri = Delaunay(uv, qhull_options="QJ Qbb Qc").simplices
    except QhullError:
        return np.zeros((0, 3), dtype=np.int64)
    a, b, c = (uv[tri[:, i]] for i in range(3))
    ccw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = np.where((ccw < 0)[:, None], tri[:, ::-1], tri)
    # The height of the points nearest the middle, above the mean: which side bulges. (A flat
    # sheet keeps the third axis that the sign convention of the first two sets.)
    height = centred @ axes[2]
    middle = np.argsort(np.linalg.norm(uv, axis=1), kind="stable")[:max(3, len(uv) // 10)]
    if float(np.mean(height[middle])) < -1e-6 * float(np.abs(centred).max()):
        tri = tri[:, ::-1]
    return tri


def _radial(centred: np.ndarray) -> np.ndarray | None:
    """Triangles of the directions from the centroid on the unit sphere, outward; None if the
    directions do not span 3D. Hull facets that face the centroid (the lid that closes the
    hull of directions covering less than a sphere) are not surface."""
    radius = np.linalg.norm(centred, axis=1)
    usable = np.flatnonzero(radius > 1e-9 * radius.max())
    if len(usable) < 4:
        return None
    directions = centred[usable] / radius[usable, None]
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(directions)
    except QhullError:
        return None
    # equations: n . x + d <= 0 inside, n outward; the centroid (the origin) outside a facet
    # (d > 0) means the facet faces it.
    outward = hull.equations[:, 3] < 0
    tri, normals = hull.simplices[outward], hull.equations[outward, :3]
    a, b, c = (directions[tri[:, i]] for i in range(3))
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), normals) < 0
    tri = np.where(flip[:, None], tri[:, ::-1], tri)
    return usable[tri]


def _edge_lengths(points: np.ndarray, tri: np.ndarray):
    """The longest edge of each triangle (T,) and the lengths of the distinct edges."""
    pairs = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    lengths = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
    longest = lengths.reshape(3, -1).max(axis=0)
    _, first = np.unique(np.sort(pairs, axis=1), axis=0, return_index=True)
    return longest, lengths[first]


__all__ = ["surface_faces", "GAP_FACTOR", "THIN"]
