"""Which MRI marker is which skin marker: a segment's cluster matched to the MRI's markers.

`skel mri` finds the gadolinium marker centres of a scan and numbers them (MRI1, MRI2, ...) in
no particular order; the trial names its markers as the lab did. `match_cluster` finds the
rigid motion that carries the cluster in the reference posture onto a subset of the MRI
markers, and with it the assignment, by hypothesis and test:

1. every triangle of three cluster markers against every ordered triple of MRI markers whose
   side lengths agree within `GATE_MM` (distances are what a rigid motion keeps);
2. the rigid fit of each such triangle; the cluster moved by it; each cluster marker paired with
   an MRI marker within `GATE_MM` by an optimal assignment (scipy's ``linear_sum_assignment``);
3. the fit refined on all pairs, twice; the assignments ranked by a truncated least-squares
   score: the RMS over the cluster's markers with each marker left unpaired counted at
   `GATE_MM`, unless the fit puts it outside the scan's field of view (``inside``), where it
   cannot have been seen. A wrong constellation pairs a few markers well and leaves others
   unpaired, which this score charges; ranked by the number of pairs instead, 25 of 100 random
   other layouts of 8 markers were accepted with 5-6 pairs, none with the score.

Every permutation that a rigid fit could explain is reached from one of its triangles, so the
search is exhaustive where it matters, at O(M_cluster^3 M_mri^3) distance tests.

It refuses (`SkelError` naming the candidates and their residuals) when

* the best score exceeds `MAX_RMS_MM` (6 mm). Marker centres are located to about 1 mm per
  axis in each modality, and skin markers move over the bone by a few mm between a supine scan
  and a standing reference posture. On layouts of 8 markers 20 mm or more apart, the right
  pairing scores under 4 mm with 2 mm of noise per coordinate (under 5.3 mm with one marker
  undetected), while another subject's layout scored under 6 mm in 1 of 200 draws (under 8 mm
  in 5): a worse best fit means another constellation (wrong segment, wrong trial, markers
  moved between the sessions);
* another assignment (not a subset of the best) is not clearly worse: its summed squares
  exceed the best's by less than ``AMBIGUITY_LR * sigma^2``, with sigma^2 the noise variance
  per coordinate that the best fit shows (its squares over 3 M - 6 degrees of freedom; at least
  `SIGMA_FLOOR_MM` squared, the localisation error of a gadolinium marker's centre). For
  Gaussian noise the excess is twice the log-likelihood ratio of the two pairings: 14 means
  the best is about 1000 times likelier. A runner-up this close means the constellation
  nearly repeats under a rigid motion (a symmetric layout, or markers closer than the noise
  can separate) and no residual can tell the assignments apart.

A segment that is ambiguous alone is matched again among the fits that turn it as the other
segment's turns (`match_segments`, `MAX_TURN_DEG`).

Cluster markers with no MRI marker within `GATE_MM` after the fit (outside the scan's field of
view) are left out and listed; MRI markers no cluster claims (another segment's, or a false
detection) are ignored. At least `MIN_PAIRS` pairs are needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from ..errors import SkelError
from ..geometry import fit_rigid, transform_points

#: Largest plausible score (RMS residual, unpaired markers at the gate), mm (module notes).
MAX_RMS_MM = 6.0
#: A pair is accepted within this distance after the fit, mm: beyond the worst plausible single
#: marker error, below the 20 mm or more between neighbouring markers of a cluster.
GATE_MM = 12.0
#: A runner-up within AMBIGUITY_LR * sigma^2 (mm^2) of the best makes the match ambiguous.
AMBIGUITY_LR = 14.0
SIGMA_FLOOR_MM = 0.5
#: Largest turn between the lab -> scanner fits of two segments of one leg (deg): far above
#: the change of knee angles between an extended scan and an extended reference posture, far
#: below the half turn of a cluster's near-twin.
MAX_TURN_DEG = 45.0
#: Fewest pairs for a rigid fit.
MIN_PAIRS = 3
#: Triangles flatter than this (smallest angle, deg) are poor hypotheses and skipped.
MIN_TRIANGLE_DEG = 10.0


@dataclass(frozen=True)
class Match:
    """The assignment of one cluster to the MRI markers.

    ``pairs`` cluster name -> MRI name; ``T_mri_cluster`` (4, 4) the rigid fit (cluster
    reference posture -> scanner, mm); ``rms_mm`` its residual; ``unmatched`` cluster markers
    without an MRI marker; ``runner_up`` the next-best distinct assignment ``(pairs, rms_mm)``
    or None.
    """

    pairs: dict
    T_mri_cluster: np.ndarray
    rms_mm: float
    unmatched: tuple
    runner_up: tuple | None = None


def _points(named: dict, what: str) -> tuple[list, np.ndarray]:
    names = [n for n, p in named.items() if np.all(np.isfinite(p))]
    xyz = np.array([named[n] for n in names], dtype=float).reshape(-1, 3)
    if len(names) < MIN_PAIRS:
        raise SkelError(f"expected at least {MIN_PAIRS} {what} with finite positions, got "
                        f"{len(names)} ({names})", field="markers")
    return names, xyz


def _triangles(xyz: np.ndarray) -> np.ndarray:
    """Index triples of well-shaped triangles (smallest angle above MIN_TRIANGLE_DEG)."""
    keep = []
    for tri in combinations(range(len(xyz)), 3):
        a, b, c = xyz[list(tri)]
        sides = np.array([np.linalg.norm(b - c), np.linalg.norm(a - c), np.linalg.norm(a - b)])
        if sides.min() <= 0:
            continue
        # smallest angle faces the shortest side (law of cosines)
        i = int(np.argmin(sides))
        o = np.delete(sides, i)
        cosine = (o[0] ** 2 + o[1] ** 2 - sides[i] ** 2) / (2 * o[0] * o[1])
        if np.degrees(np.arccos(np.clip(cosine, -1, 1))) >= MIN_TRIANGLE_DEG:
            keep.append(tri)
    return np.array(keep, dtype=int).reshape(-1, 3)


def _assign(P: np.ndarray, Q: np.ndarray, T: np.ndarray, inside):
    """Optimal pairing of the moved cluster P with Q within the gate, the refined fit, its
    RMS over the pairs and its score: the RMS with each unpaired marker the fit puts inside
    the scan counted at the gate (a truncated least-squares cost)."""
    from scipy.optimize import linear_sum_assignment

    for _ in range(3):
        moved = transform_points(T, P)
        d = np.linalg.norm(moved[:, None] - Q[None], axis=-1)
        rows, cols = linear_sum_assignment(np.where(d < GATE_MM, d, 1e6))
        ok = d[rows, cols] < GATE_MM
        rows, cols = rows[ok], cols[ok]
        if len(rows) < MIN_PAIRS:
            return None
        T_new, rms = fit_rigid(P[rows], Q[cols])
        if not np.all(np.isfinite(T_new)):
            return None
        T = T_new[0]
    unpaired = np.setdiff1d(np.arange(len(P)), rows)
    seen = inside(transform_points(T, P[unpaired])) if inside is not None and len(unpaired) \
        else np.ones(len(unpaired), bool)
    squares = len(rows) * float(rms[0]) ** 2 + int(np.sum(seen)) * GATE_MM ** 2
    score = np.sqrt(squares / (len(rows) + int(np.sum(seen))))
    return tuple(zip(rows.tolist(), cols.tolist())), T, float(rms[0]), float(score), squares


class _Ambiguous(SkelError):
    """Two assignments fit about equally well (`match_segments` may resolve it)."""


def _turn_deg(R_a, R_b) -> float:
    cosine = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def match_cluster(cluster: dict, mri: dict, *, segment: str = "cluster",
                  inside=None, near_rotation=None) -> Match:
    """Assign the markers of one cluster (reference posture, lab mm) to MRI markers (scanner mm).

    Parameters
    ----------
    cluster : dict of str to (3,)
        The segment's markers in the reference posture; NaN markers are left out.
    mri : dict of str to (3,)
        All marker centres of the scan (``markers.csv`` of `skel mri`).
    segment : str
        For the messages.
    inside : callable, optional
        ``inside(points (K, 3)) -> (K,) bool``: whether scanner points lie in the scan's field
        of view. A cluster marker the fit puts outside it may lack an MRI marker at no cost;
        without it, every unpaired marker costs the gate.
    near_rotation : (3, 3), optional
        Keep only fits whose rotation (lab -> scanner) is within `MAX_TURN_DEG` of this one
        (another segment's, see `match_segments`).

    Returns
    -------
    Match

    Raises
    ------
    SkelError
        With the candidates and their residuals, when no assignment is plausible or two fit
        about equally well (module notes).
    """
    names_c, P = _points(cluster, f"markers of segment {segment!r}")
    names_m, Q = _points(mri, "MRI markers")
    DP = np.linalg.norm(P[:, None] - P[None], axis=-1)
    DQ = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
    m = len(Q)
    i, j, k = np.meshgrid(np.arange(m), np.arange(m), np.arange(m), indexing="ij")
    distinct = (i != j) & (j != k) & (i != k)
    i, j, k = i[distinct], j[distinct], k[distinct]
    hypotheses = []
    for a, b, c in _triangles(P):
        ok = (np.abs(DQ[i, j] - DP[a, b]) < GATE_MM) & (np.abs(DQ[i, k] - DP[a, c]) < GATE_MM) \
            & (np.abs(DQ[j, k] - DP[b, c]) < GATE_MM)
        if ok.any():
            triples = np.stack([i[ok], j[ok], k[ok]], axis=1)
            T, _ = fit_rigid(np.broadcast_to(P[[a, b, c]], (len(triples), 3, 3)), Q[triples])
            hypotheses.append(T[np.isfinite(T).all(axis=(1, 2))])
    found: dict[tuple, tuple] = {}
    if hypotheses:
        T = np.concatenate(hypotheses)
        # the nearest MRI marker of each moved cluster marker, -1 beyond the gate: hypotheses
        # with the same pairing refine to the same fit, so each pairing is refined once
        d = np.linalg.norm(transform_points(T, P)[:, :, None] - Q[None, None], axis=-1)
        near = np.where(d.min(axis=2) < GATE_MM, d.argmin(axis=2), -1)
        keys, first = np.unique(near, axis=0, return_index=True)
        count = (keys >= 0).sum(axis=1)
        for index in first[count >= max(MIN_PAIRS, count.max() - 1)]:
            result = _assign(P, Q, T[index], inside)
            if result is not None and result[0] not in found:
                found[result[0]] = result
    if not found:
        raise SkelError(f"segment {segment!r}: no {MIN_PAIRS} of its markers {names_c} match "
                        f"the distances between the MRI markers {names_m} within {GATE_MM} mm",
                        field="markers")
    ranked = sorted(found.values(), key=lambda r: r[3])
    if near_rotation is not None:
        ranked = [r for r in ranked if _turn_deg(r[1][:3, :3], near_rotation) <= MAX_TURN_DEG]
        if not ranked:
            raise SkelError(f"segment {segment!r}: no assignment turns the cluster within "
                            f"{MAX_TURN_DEG} deg of the other segment's", field="markers")
    best = ranked[0]

    def named(result):
        return {names_c[p]: names_m[q] for p, q in result[0]}

    def describe(result):
        pairs = ", ".join(f"{names_m[q]}={names_c[p]}" for p, q in result[0])
        left = len(names_c) - len(result[0])
        return f"{pairs} (RMS {result[3]:.2f} mm" + (f" with {left} unpaired)" if left else ")")

    best_pairs = set(best[0])
    rivals = [r for r in ranked[1:] if not set(r[0]) <= best_pairs]
    runner = rivals[0] if rivals else None
    if best[3] > MAX_RMS_MM:
        raise SkelError(f"segment {segment!r}: the best assignment {describe(best)} leaves an "
                        f"RMS above {MAX_RMS_MM} mm, implausible for the same skin markers"
                        + (f"; next {describe(runner)}" if runner else ""), field="markers")
    variance = max(len(best[0]) * best[2] ** 2 / max(3 * len(best[0]) - 6, 1),
                   SIGMA_FLOOR_MM ** 2)
    if runner is not None and runner[4] - best[4] < AMBIGUITY_LR * variance:
        raise _Ambiguous(f"segment {segment!r}: two assignments fit about equally well: "
                        f"{describe(best)} and {describe(runner)}; the constellation is too "
                        "symmetric to tell; give --marker-map", field="markers")
    pairs = named(best)
    unmatched = tuple(n for n in names_c if n not in pairs)
    return Match(pairs, best[1], best[2], unmatched,
                 (named(runner), runner[3]) if runner is not None else None)


def match_segments(clusters: dict, mri: dict, *, inside=None) -> dict:
    """`match_cluster` for each segment (name -> {marker: (3,)}); refuses when two segments
    claim the same MRI marker.

    The scan and the reference posture both have the knee extended, so the rigid motions that
    carry the thigh's and the shank's clusters into the scanner differ by little (the change of
    knee angles between the two, a few degrees). A segment whose constellation is ambiguous is
    matched again among the fits within `MAX_TURN_DEG` of a segment that was not: a cluster's
    near-twin is mostly the same band of markers turned half a turn about the limb's
    anterior axis, which this rules out.
    """
    matches, ambiguous = {}, {}
    for seg, points in clusters.items():
        try:
            matches[seg] = match_cluster(points, mri, segment=seg, inside=inside)
        except _Ambiguous as exc:
            ambiguous[seg] = exc
    for seg, exc in ambiguous.items():
        if not matches:
            raise SkelError(exc.reason, field=exc.field) from None
        anchor = next(iter(matches.values())).T_mri_cluster[:3, :3]
        try:
            matches[seg] = match_cluster(clusters[seg], mri, segment=seg, inside=inside,
                                         near_rotation=anchor)
        except SkelError as again:
            raise SkelError(again.reason, field=again.field) from None
    matches = {seg: matches[seg] for seg in clusters}
    names = list(matches)
    for a, b in zip(names, names[1:]):
        turn = _turn_deg(matches[a].T_mri_cluster[:3, :3], matches[b].T_mri_cluster[:3, :3])
        if turn > MAX_TURN_DEG:
            raise SkelError(f"segments {a!r} and {b!r} match the scan with fits {turn:.0f} deg "
                            f"apart (at most {MAX_TURN_DEG:g} for one leg in one posture): "
                            "one of them is matched to the wrong markers; give --marker-map",
                            field="markers")
    owner: dict[str, str] = {}
    for seg, match in matches.items():
        for mocap, mri_name in match.pairs.items():
            if mri_name in owner:
                raise SkelError(f"MRI marker {mri_name} matches a marker of segment "
                                f"{owner[mri_name]!r} and {mocap} of segment {seg!r}; give "
                                "--marker-map", field="markers")
            owner[mri_name] = seg
    return matches


def parse_marker_map(specs) -> dict[str, str]:
    """``["MRI1=THIGH_1,MRI2=THIGH_2", ...]`` -> {mocap name: MRI name}."""
    out: dict[str, str] = {}
    for spec in specs or ():
        for item in str(spec).split(","):
            item = item.strip()
            if not item:
                continue
            mri_name, sep, mocap = item.partition("=")
            if not sep or not mri_name.strip() or not mocap.strip():
                raise SkelError(f"expected MRI_NAME=MOCAP_NAME, got {item!r}",
                                field="--marker-map")
            mri_name, mocap = mri_name.strip(), mocap.strip()
            if mocap in out or mri_name in out.values():
                raise SkelError(f"{item!r} repeats a marker", field="--marker-map")
            out[mocap] = mri_name
    return out


__all__ = ["Match", "match_cluster", "match_segments", "parse_marker_map", "MAX_RMS_MM",
           "GATE_MM", "MIN_PAIRS", "AMBIGUITY_LR", "SIGMA_FLOOR_MM", "MAX_TURN_DEG"]
