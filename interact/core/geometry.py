"""Planar geometry, batched over leading axes with numpy broadcasting.

Conventions: SI units, angles counter-clockwise from +x wrapped to [-pi, pi), boxes given by
their geometric centre, heading, length (along the heading) and width. Box corners are ordered
as in nuPlan / PDM: front-left, rear-left, rear-right, front-right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT = range(4)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles [rad] to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class SE2:
    """Rigid 2-D transform ``dst_from_src``: maps points given in frame ``src`` into frame ``dst``.

    ``x, y`` are the origin of ``src`` expressed in ``dst`` [m]; ``yaw`` the rotation of ``src``
    relative to ``dst`` [rad]. Fields broadcast over any leading batch shape.
    """

    x: np.ndarray | float
    y: np.ndarray | float
    yaw: np.ndarray | float

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Transform points ``xy`` (..., 2) from ``src`` into ``dst``; the fields broadcast against ``xy[..., 0]``."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        xy = np.asarray(xy, dtype=float)
        px, py = xy[..., 0], xy[..., 1]
        return np.stack([c * px - s * py + self.x, s * px + c * py + self.y], axis=-1)

    def apply_heading(self, heading: np.ndarray | float) -> np.ndarray:
        """Transform headings [rad] from ``src`` into ``dst``."""
        return wrap_angle(np.asarray(heading) + self.yaw)

    def inverse(self) -> SE2:
        """``src_from_dst``."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        # Negating a yaw of exactly -pi gives +pi, outside [-pi, pi): wrap like every other angle.
        return SE2(-(c * self.x + s * self.y), s * self.x - c * self.y, wrap_angle(-np.asarray(self.yaw)))

    def compose(self, other: SE2) -> SE2:
        """``self @ other``: for ``a_from_b.compose(b_from_c)`` returns ``a_from_c``."""
        xy = self.apply(np.stack(np.broadcast_arrays(other.x, other.y), axis=-1))
        return SE2(xy[..., 0], xy[..., 1], wrap_angle(np.asarray(self.yaw) + other.yaw))


def box_corners(
    center_xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes: front-left, rear-left, rear-right, front-right.

    center_xy (..., 2) [m]; heading, length, width (...) broadcast against it.
    """
    center_xy = np.asarray(center_xy, dtype=float)
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * np.asarray(length), 0.5 * np.asarray(width)
    fwd = np.stack([c * hl, s * hl], axis=-1)
    left = np.stack([-s * hw, c * hw], axis=-1)
    return np.stack(
        [center_xy + fwd + left, center_xy - fwd + left, center_xy - fwd - left, center_xy + fwd - left],
        axis=-2,
    )


def box_overlap_depth(
    center_a: np.ndarray,
    heading_a: np.ndarray,
    length_a: np.ndarray,
    width_a: np.ndarray,
    center_b: np.ndarray,
    heading_b: np.ndarray,
    length_b: np.ndarray,
    width_b: np.ndarray,
) -> np.ndarray:
    """Signed penetration depth [m] of oriented boxes A and B by the separating-axis theorem.

    For each of the four face normals n of the two boxes the overlap of the projections is
    ``o_n = r_A(n) + r_B(n) - |(c_B - c_A) . n|`` with ``r(n) = l/2 |n . u| + w/2 |n . v|``; the
    result is ``min_n o_n``. Positive values are the exact minimum translation distance that
    separates intersecting boxes; a negative value means the boxes are disjoint (its magnitude
    is a lower bound of their Euclidean distance). All inputs broadcast; centres are (..., 2).
    """
    d = np.asarray(center_b) - np.asarray(center_a)
    ca, sa = np.cos(heading_a), np.sin(heading_a)
    cb, sb = np.cos(heading_b), np.sin(heading_b)
    # Offset of B expressed in A's axes and of A expressed in B's axes (sign irrelevant).
    dxa = np.abs(d[..., 0] * ca + d[..., 1] * sa)
    dya = np.abs(-d[..., 0] * sa + d[..., 1] * ca)
    dxb = np.abs(d[..., 0] * cb + d[..., 1] * sb)
    dyb = np.abs(-d[..., 0] * sb + d[..., 1] * cb)
    cos_rel = np.abs(ca * cb + sa * sb)
    sin_rel = np.abs(sa * cb - ca * sb)
    hla, hwa = 0.5 * np.asarray(length_a), 0.5 * np.asarray(width_a)
    hlb, hwb = 0.5 * np.asarray(length_b), 0.5 * np.asarray(width_b)
    o1 = hla + hlb * cos_rel + hwb * sin_rel - dxa
    o2 = hwa + hlb * sin_rel + hwb * cos_rel - dya
    o3 = hlb + hla * cos_rel + hwa * sin_rel - dxb
    o4 = hwb + hla * sin_rel + hwa * cos_rel - dyb
    return np.minimum(np.minimum(o1, o2), np.minimum(o3, o4))


def segment_intersects_box(
    p0: np.ndarray, p1: np.ndarray, center: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Whether segments p0-p1 (..., 2) touch oriented boxes (slab test in the box frame; touching counts).

    ``center`` (..., 2) [m]; ``heading`` [rad], ``length`` and ``width`` [m] (...) broadcast against it.
    A degenerate segment (p0 == p1) is a point-in-box test.
    """
    c, s = np.cos(heading), np.sin(heading)
    rel0 = np.asarray(p0, dtype=float) - center
    rel1 = np.asarray(p1, dtype=float) - center
    q0 = np.stack([rel0[..., 0] * c + rel0[..., 1] * s, -rel0[..., 0] * s + rel0[..., 1] * c], axis=-1)
    q1 = np.stack([rel1[..., 0] * c + rel1[..., 1] * s, -rel1[..., 0] * s + rel1[..., 1] * c], axis=-1)
    half = np.stack(np.broadcast_arrays(0.5 * np.asarray(length), 0.5 * np.asarray(width)), axis=-1)
    direction = q1 - q0
    t_lo = np.zeros(np.broadcast(q0[..., 0], half[..., 0]).shape)
    t_hi = np.ones_like(t_lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(2):
            dk, qk, hk = direction[..., k], q0[..., k], half[..., k]
            parallel = np.abs(dk) < 1e-12
            ta = (-hk - qk) / dk
            tb = (hk - qk) / dk
            lo = np.where(parallel, np.where(np.abs(qk) <= hk, -np.inf, np.inf), np.minimum(ta, tb))
            hi = np.where(parallel, np.where(np.abs(qk) <= hk, np.inf, -np.inf), np.maximum(ta, tb))
            t_lo = np.maximum(t_lo, lo)
            t_hi = np.minimum(t_hi, hi)
    return t_lo <= t_hi


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test: points (..., 2), polygon (V, 2) (open or closed ring) -> (...) bool."""
    points, polygon = np.asarray(points, dtype=float), np.asarray(polygon, dtype=float)
    px, py = points[..., 0][..., None], points[..., 1][..., None]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (px < x_at), axis=-1) % 2 == 1


def polyline_arclength(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) [m] of a polyline (P, 2), starting at 0."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_heading(xy: np.ndarray) -> np.ndarray:
    """Per-vertex heading (P,) [rad] of a polyline (P, 2): central differences, one-sided at the ends."""
    d = np.gradient(xy, axis=0) if len(xy) > 2 else np.repeat(np.diff(xy, axis=0), len(xy), axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def project_to_polyline(
    points: np.ndarray, xy: np.ndarray, s: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset of points (..., 2) on a polyline (P >= 2, 2).

    Returns ``(s_proj, lateral)`` with shapes (...) [m], for the closest point of the polyline.
    The lateral offset is positive to the left of the direction of travel. Beyond the ends the
    first / last segment is extended as a straight line, so points behind the start get negative
    arc length (used for un-clipped progress). ``s`` (P,) is the cumulative arc length if known.
    """
    points = np.asarray(points, dtype=float)
    if s is None:
        s = polyline_arclength(xy)
    a = xy[:-1]
    seg = xy[1:] - a
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    degenerate = seg_len < 1e-9
    u = seg / np.where(degenerate, 1.0, seg_len)[:, None]
    rel = points[..., None, :] - a  # (..., P-1, 2)
    along = rel[..., 0] * u[:, 0] + rel[..., 1] * u[:, 1]
    across = -rel[..., 0] * u[:, 1] + rel[..., 1] * u[:, 0]
    lo = np.zeros(len(seg_len))
    hi = seg_len.copy()
    proper = np.flatnonzero(~degenerate)
    if proper.size:
        lo[proper[0]] = -np.inf
        hi[proper[-1]] = np.inf
    t = np.clip(along, lo, hi)
    dist2 = (along - t) ** 2 + across**2
    # A zero-length segment (repeated vertex, e.g. a stopped trajectory) has u = 0, which would put every
    # point at distance 0 from it; its true distance is that of the vertex, already covered by its
    # neighbours, so it is skipped unless the whole polyline is one point.
    if proper.size:
        dist2 = np.where(degenerate, np.inf, dist2)
    else:
        dist2 = rel[..., 0] ** 2 + rel[..., 1] ** 2
    best = np.argmin(dist2, axis=-1)[..., None]
    s_proj = s[:-1][best[..., 0]] + np.take_along_axis(t, best, axis=-1)[..., 0]
    lateral = np.take_along_axis(across, best, axis=-1)[..., 0]
    return s_proj, lateral


def interpolate_polyline(xy: np.ndarray, s: np.ndarray, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (..., 2) and headings (...) at arc lengths ``s_query`` along a polyline.

    Linear interpolation between vertices; beyond the ends the end segments are extended straight.
    ``s`` (P,) is the polyline's cumulative arc length (strictly increasing).
    """
    s_query = np.asarray(s_query, dtype=float)
    idx = np.clip(np.searchsorted(s, s_query, side="right") - 1, 0, len(s) - 2)
    s0, s1 = s[idx], s[idx + 1]
    w = (s_query - s0) / np.maximum(s1 - s0, 1e-9)
    p0, p1 = xy[idx], xy[idx + 1]
    pos = p0 + w[..., None] * (p1 - p0)
    d = p1 - p0
    return pos, np.arctan2(d[..., 1], d[..., 0])
