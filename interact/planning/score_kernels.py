"""Compiled inner loops of the PDM score (``interact.planning.score``, whose module docstring defines the terms).

Every kernel is ``@njit(cache=True)``: it compiles on its first call (a few seconds) and is loaded from numba's
on-disk cache afterwards. The score calls them over a batch of K anchors x S samples x T+1 steps against A
agents, where numpy spent most of its time in the overhead of many small array operations; each kernel is
one pass over that batch. The floating-point operations are those of the numpy formulas they replaced, in
the same order, so the discrete score is reproduced exactly; loops only skip work whose result is known (a
TTC pair outside the corridor scores 1, a corner deep inside the drivable area contributes 0).

Argument groups, assembled once per call by ``score.py``:

* ``ego`` = (centre (K, S, T+1, 2), rear axle x, y, cos ψ, sin ψ, |v|) [m, m/s], each (K, S, T+1) but the centre;
* ``agents`` = (centre (Kp, F+1, A, 2), heading (Kp, F+1, A), velocity (Kp, F+1, A, 2), speed, active (Kp, F+1, A),
  length, width, half-diagonal, static, collision floor (A,)), read at prediction row ``kp[k]`` and step ``tidx[t]``;
* ``raster`` = ((x0, y0, resolution, rows, cols), lane slots (rows cols, slots), drivable, signed distance,
  speed limit (rows cols,), index of the extra "drivable but in no lane" polygon) of ``RoadMap.raster``;
* pair candidates as triples of int arrays (anchor k, step or slot t, agent a).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# corners in PDM's order FL, RL, RR, FR as signs of the (forward, left) half extents
_FRONT = (1.0, -1.0, -1.0, 1.0)
_LEFT = (1.0, 1.0, -1.0, -1.0)


# ------------------------------------------------------------------------------------------------ per state
@njit(cache=True)
def ego_states(states, columns, rear_axle_to_center):
    """Per-state ego quantities of rear-axle states (K, S, T+1, 7) whose ``columns`` are (x, y, ψ, v): x, y, ψ,
    cos ψ, sin ψ, |v| (K, S, T+1) each, the box centre c = (x, y) + d (cos ψ, sin ψ) (K, S, T+1, 2) and the step
    |c_t - c_{t-1}| [m] (0 at t = 0)."""
    col_x, col_y, col_heading, col_speed = columns
    num_anchors, num_samples, num_times, _ = states.shape
    shape = (num_anchors, num_samples, num_times)
    x, y, heading, cos, sin = np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape)
    speed, step, center = np.empty(shape), np.empty(shape), np.empty(shape + (2,))
    for k in range(num_anchors):
        for s in range(num_samples):
            for t in range(num_times):
                h = states[k, s, t, col_heading]
                x[k, s, t], y[k, s, t], heading[k, s, t] = states[k, s, t, col_x], states[k, s, t, col_y], h
                cos[k, s, t], sin[k, s, t] = math.cos(h), math.sin(h)
                speed[k, s, t] = abs(states[k, s, t, col_speed])
                center[k, s, t, 0] = cos[k, s, t] * rear_axle_to_center + x[k, s, t]
                center[k, s, t, 1] = sin[k, s, t] * rear_axle_to_center + y[k, s, t]
                step[k, s, t] = math.hypot(center[k, s, t, 0] - center[k, s, t - 1, 0],
                                           center[k, s, t, 1] - center[k, s, t - 1, 1]) if t else 0.0
    return x, y, heading, cos, sin, speed, center, step


@njit(cache=True)
def comfort_inputs(states, columns):
    """The raw comfort signals (5, K S, T+1) of states (K, S, T+1, 7) whose ``columns`` are (a, ψ), one per
    filtered signal: a, |a| (|(a_x, a_y)| with a_y = 0), a, and twice the heading ψ unwrapped like PDM:
    ψ_t - 2π n_t, n_t the running sum of round((ψ_u - ψ_{u-1}) / 2π) (half to even) over u <= t."""
    col_accel, col_heading = columns
    num_anchors, num_samples, num_times, _ = states.shape
    out = np.empty((5, num_anchors * num_samples, num_times))
    for k in range(num_anchors):
        for s in range(num_samples):
            n = k * num_samples + s
            turns = 0.0
            for t in range(num_times):
                accel, heading = states[k, s, t, col_accel], states[k, s, t, col_heading]
                if t:
                    turns += np.rint((heading - states[k, s, t - 1, col_heading]) / (2.0 * np.pi))
                out[0, n, t], out[1, n, t], out[2, n, t] = accel, abs(accel), accel
                out[3, n, t] = out[4, n, t] = heading - 2.0 * np.pi * turns
    return out


# ------------------------------------------------------------------------------------------------ geometry
@njit(cache=True)
def overlap_depth(ax, ay, ca, sa, hla, hwa, bx, by, cb, sb, hlb, hwb):
    """SAT penetration depth [m] of boxes A and B (``geometry.box_overlap_depth``): centres (x, y), heading
    cos / sin, half length / width. o_n = r_A(n) + r_B(n) - |(c_B - c_A) . n| over the four face normals,
    min_n o_n; >= 0 iff the boxes touch."""
    dx, dy = bx - ax, by - ay
    dxa = abs(dx * ca + dy * sa)
    dya = abs(-dx * sa + dy * ca)
    dxb = abs(dx * cb + dy * sb)
    dyb = abs(-dx * sb + dy * cb)
    cos_rel = abs(ca * cb + sa * sb)
    sin_rel = abs(sa * cb - ca * sb)
    o1 = hla + hlb * cos_rel + hwb * sin_rel - dxa
    o2 = hwa + hlb * sin_rel + hwb * cos_rel - dya
    o3 = hlb + hla * cos_rel + hwa * sin_rel - dxb
    o4 = hwb + hla * sin_rel + hwa * cos_rel - dyb
    return min(min(o1, o2), min(o3, o4))


@njit(cache=True)
def _slab(q0, q1, half):
    """The interval of u in which q0 + u (q1 - q0) lies in the slab |q| <= half (empty: lo > hi)."""
    d = q1 - q0
    if abs(d) < 1e-12:  # parallel to the slab: inside it everywhere or nowhere
        return (-np.inf, np.inf) if abs(q0) <= half else (np.inf, -np.inf)
    ua, ub = (-half - q0) / d, (half - q0) / d
    return min(ua, ub), max(ua, ub)


@njit(cache=True)
def segment_touches_box(x0, y0, x1, y1, bx, by, cb, sb, hl, hw):
    """Whether segment (x0, y0)-(x1, y1) touches box B (``geometry.segment_intersects_box``): in B's frame
    the segment q(u) = q0 + u (q1 - q0), u in [0, 1], is clipped to both slabs |q_x| <= hl, |q_y| <= hw; it
    touches iff the clipped interval is not empty."""
    rx0, ry0, rx1, ry1 = x0 - bx, y0 - by, x1 - bx, y1 - by
    lo_x, hi_x = _slab(rx0 * cb + ry0 * sb, rx1 * cb + ry1 * sb, hl)
    lo_y, hi_y = _slab(-rx0 * sb + ry0 * cb, -rx1 * sb + ry1 * cb, hw)
    return max(max(0.0, lo_x), lo_y) <= min(min(1.0, hi_x), hi_y)


# ------------------------------------------------------------------------------------------------ raster
@njit(cache=True)
def _cell(x, y, grid):
    """Flat index of the raster cell (row, col) = (floor((y - y0) / res), floor((x - x0) / res)), clipped to the
    raster, and whether the point lies on the raster (``Grid.cell_of``)."""
    x0, y0, res, rows, cols = grid
    col = math.floor((x - x0) / res)
    row = math.floor((y - y0) / res)
    inside = 0 <= row < rows and 0 <= col < cols
    return min(max(row, 0), rows - 1) * cols + min(max(col, 0), cols - 1), inside


@njit(cache=True)
def lane_flags(xy, table, raster):
    """Whether points xy (N, 2) lie on the raster in a lane l with table[l] (N,) (an empty slot, -1, reads the
    table's last, "no lane" entry)."""
    grid, lane_slots = raster[0], raster[1]
    out = np.zeros(len(xy), np.bool_)
    for i in range(len(xy)):
        cell, inside = _cell(xy[i, 0], xy[i, 1], grid)
        if inside:
            for slot in range(lane_slots.shape[1]):
                if table[lane_slots[cell, slot]]:
                    out[i] = True
    return out


@njit(cache=True)
def overspeed(ego, default, raster):
    """max(0, |v_t| - v_lim(c_t)) (K, S, T) [m/s] for t = 1..T, v_lim the raster's float32 (highest lane) limit at
    the box centre c_t, the float32 ``default`` off the raster or off the lanes (NaN cells)."""
    center, speed = ego[0], ego[5]
    grid, limits = raster[0], raster[4]
    num_anchors, num_samples, num_times = speed.shape
    out = np.empty((num_anchors, num_samples, num_times - 1))
    for k in range(num_anchors):
        for s in range(num_samples):
            for t in range(1, num_times):
                cell, inside = _cell(center[k, s, t, 0], center[k, s, t, 1], grid)
                limit = limits[cell]
                limit = limit if inside and math.isfinite(limit) else default
                out[k, s, t - 1] = max(speed[k, s, t] - limit, 0.0)
    return out


@njit(cache=True)
def route_coordinates(xy, nearest, route_xy, route_s, route_tangent):
    """Arc length s (clamped to [0, s_P]) and signed lateral offset d (left positive) [m] (N,) of points xy (N, 2)
    projected on the tangent of their nearest route vertex n: s = s_n + (p - v_n) . τ_n, d = τ_n x (p - v_n)."""
    s = np.empty(len(xy))
    d = np.empty(len(xy))
    for i in range(len(xy)):
        n = nearest[i]
        rx, ry = xy[i, 0] - route_xy[n, 0], xy[i, 1] - route_xy[n, 1]
        tx, ty = route_tangent[n, 0], route_tangent[n, 1]
        s[i] = min(max(route_s[n] + rx * tx + ry * ty, 0.0), route_s[-1])
        d[i] = tx * ry - ty * rx
    return s, d


@njit(cache=True)
def _corner_polygons(cx, cy, cos, sin, half_length, half_width, raster, polygons):
    """Fill ``polygons`` (4 corners, slots) with the ids of the polygons holding each corner of the box at
    (cx, cy): its cell's lanes, in slot 0 of a drivable cell in no lane the extra polygon, -1 for none (slots fill
    from 0); returns NON_DRIVABLE, a corner off the drivable area."""
    grid, lane_slots, drivable, extra = raster[0], raster[1], raster[2], raster[5]
    fx, fy = cos * half_length, sin * half_length
    lx, ly = -sin * half_width, cos * half_width
    off_road = False
    for c in range(4):
        cell, inside = _cell((cx + _FRONT[c] * fx) + _LEFT[c] * lx, (cy + _FRONT[c] * fy) + _LEFT[c] * ly, grid)
        on_road = inside and drivable[cell]
        off_road |= not on_road
        for slot in range(polygons.shape[1]):
            lane = lane_slots[cell, slot] if inside else -1
            polygons[c, slot] = extra if slot == 0 and lane < 0 and on_road else lane
    return off_road


@njit(cache=True)
def box_area_flags(cx, cy, cos, sin, half_length, half_width, raster, polygons):
    """(MULTIPLE_LANES, NON_DRIVABLE) of one ego box: the polygons holding its four corners number more than
    one and none holds all four; a corner is off the drivable area. ``polygons`` (4, slots) is scratch space."""
    off_road = _corner_polygons(cx, cy, cos, sin, half_length, half_width, raster, polygons)
    num_slots = polygons.shape[1]
    first, several = -1, False
    for c in range(4):
        for slot in range(num_slots):
            polygon = polygons[c, slot]
            if polygon >= 0:
                several |= first >= 0 and polygon != first
                first = polygon if first < 0 else first
    if not several:
        return False, off_road
    for slot0 in range(num_slots):  # a polygon of corner 0 that also holds corners 1-3
        polygon = polygons[0, slot0]
        if polygon < 0:
            continue
        holds_all = True
        for c in range(1, 4):
            found = False
            for slot in range(num_slots):
                found |= polygons[c, slot] == polygon
            holds_all &= found
        if holds_all:
            return False, off_road
    return True, off_road


@njit(cache=True)
def area_flags(xy, cos, sin, half_length, half_width, raster):
    """``box_area_flags`` of N boxes, centres xy (N, 2) and heading cos / sin (N,) -> two bool (N,)."""
    multiple = np.empty(len(xy), np.bool_)
    off_road = np.empty(len(xy), np.bool_)
    polygons = np.empty((4, raster[1].shape[1]), np.int64)
    for i in range(len(xy)):
        multiple[i], off_road[i] = box_area_flags(xy[i, 0], xy[i, 1], cos[i], sin[i], half_length, half_width, raster,
                                                  polygons)
    return multiple, off_road


@njit(cache=True)
def _signed_distance(fx, fy, grid, sdf):
    """Bilinear signed distance [m] to the drivable-area boundary, positive outside (``RoadMap.signed_distance``),
    at (fx, fy) = ((x - x0) / res - 1/2, (y - y0) / res - 1/2): interpolated between the four cell centres
    around the point, plus the distance beyond the raster's edge."""
    _, _, res, rows, cols = grid
    cx = min(max(fx, 0.0), cols - 1.0)
    cy = min(max(fy, 0.0), rows - 1.0)
    j0 = min(math.floor(cx), cols - 2)
    i0 = min(math.floor(cy), rows - 2)
    wx, wy = cx - j0, cy - i0
    base = i0 * cols + j0
    value = (
        sdf[base] * (1 - wx) * (1 - wy)
        + sdf[base + 1] * wx * (1 - wy)
        + sdf[base + cols] * (1 - wx) * wy
        + sdf[base + cols + 1] * wx * wy
    )
    if fx == cx and fy == cy:  # on the raster: nothing beyond its edge
        return value
    return value + math.hypot(fx - cx, fy - cy) * res


@njit(cache=True)
def offroad_excursion(ego, half_length, half_width, raster):
    """δ (K, S) = max(0, max over steps and box corners of the signed distance to the drivable area) [m].

    On the raster the bilinear value lies within a cell diagonal √2 res of its nearest cell's value, so a
    corner whose nearest cell's value + √2 res does not exceed the deepest excursion so far (0 at first: a
    corner deep inside the drivable area) cannot raise δ and is not interpolated.
    """
    center, cos, sin = ego[0], ego[3], ego[4]
    grid, sdf = raster[0], raster[3]
    x0, y0, res, rows, cols = grid
    diagonal = math.sqrt(2.0) * res
    inverse = 1.0 / res  # the nearest cell only filters, and either cell of a point on their border bounds it
    num_anchors, num_samples, num_times = cos.shape
    out = np.zeros((num_anchors, num_samples))
    for k in range(num_anchors):
        for s in range(num_samples):
            deepest = 0.0
            for t in range(num_times):
                cx, cy = center[k, s, t, 0], center[k, s, t, 1]
                fx, fy = half_length * cos[k, s, t], half_length * sin[k, s, t]
                lx, ly = -half_width * sin[k, s, t], half_width * cos[k, s, t]
                for c in range(4):
                    x, y = (cx + _FRONT[c] * fx) + _LEFT[c] * lx, (cy + _FRONT[c] * fy) + _LEFT[c] * ly
                    qx, qy = (x - x0) * inverse, (y - y0) * inverse
                    on_raster = 0.0 <= qx < cols and 0.0 <= qy < rows  # beyond it the distance outside is added
                    if on_raster and sdf[int(qy) * cols + int(qx)] <= deepest - diagonal:
                        continue
                    deepest = max(deepest, _signed_distance((x - x0) / res - 0.5, (y - y0) / res - 0.5, grid, sdf))
            out[k, s] = deepest
    return out


@njit(cache=True)
def oncoming_stretch(step, oncoming):
    """D (N,) [m]: the longest run of consecutive ONCOMING steps, summed over step lengths, of step (N, T+1) [m]
    and oncoming (N, T+1): max_t (cum_t - start_t), cum the running sum of oncoming step lengths and start its
    value at the last step not oncoming."""
    out = np.empty(len(step))
    for i in range(len(step)):
        cum, start, best = 0.0, -np.inf, -np.inf
        for t in range(step.shape[1]):
            if oncoming[i, t]:
                cum += step[i, t]
            start = max(start, 0.0 if oncoming[i, t] else cum)
            best = max(best, cum - start)
        out[i] = best
    return out


# ------------------------------------------------------------------------------------------------ pairs
@njit(cache=True)
def box_broad_phase(center, tidx, kp, agents, reach):
    """Triples (k, n, a) whose agent centre lies within ``reach`` (A,) [m] of the bounding box of the S sample
    centres of (anchor k, slot n), the agent active at step tidx[n]; centre (K, S, N, 2)."""
    agent_xy, active = agents[0], agents[4]
    num_anchors, num_samples, num_slots, _ = center.shape
    num_agents = agent_xy.shape[2]
    size = num_anchors * num_slots * num_agents
    out_k, out_n, out_a = np.empty(size, np.int64), np.empty(size, np.int64), np.empty(size, np.int64)
    m = 0
    for k in range(num_anchors):
        for n in range(num_slots):
            lo_x = hi_x = center[k, 0, n, 0]
            lo_y = hi_y = center[k, 0, n, 1]
            for s in range(1, num_samples):
                lo_x, hi_x = min(lo_x, center[k, s, n, 0]), max(hi_x, center[k, s, n, 0])
                lo_y, hi_y = min(lo_y, center[k, s, n, 1]), max(hi_y, center[k, s, n, 1])
            row, step = kp[k], tidx[n]
            for a in range(num_agents):
                if not active[row, step, a]:
                    continue
                ax, ay = agent_xy[row, step, a, 0], agent_xy[row, step, a, 1]
                gx = max(max(lo_x - ax, ax - hi_x), 0.0)
                gy = max(max(lo_y - ay, ay - hi_y), 0.0)
                if gx * gx + gy * gy <= reach[a] * reach[a]:
                    out_k[m], out_n[m], out_a[m] = k, n, a
                    m += 1
    return out_k[:m], out_n[:m], out_a[:m]


@njit(cache=True)
def pair_candidates(ego, tidx, kp, agents, ego_radius, half_length, half_width, lateral_margin, time_hi, stride):
    """Broad phase of the continuous form: collision triples (k, t, a) and TTC triples at steps t = 0 mod
    ``stride`` (``score._pair_candidates`` gives the bounds)."""
    center, cos, sin, speed = ego[0], ego[3], ego[4], ego[5]
    agent_xy, agent_velocity, agent_speed, active, radius = agents[0], agents[2], agents[3], agents[4], agents[7]
    num_anchors, num_samples, num_times = speed.shape
    num_agents = agent_xy.shape[2]
    size = num_anchors * num_times * num_agents
    hits = np.empty((6, size), np.int64)
    m_hit = m_close = 0
    for k in range(num_anchors):
        for t in range(num_times):
            mean_x = mean_y = ex = ey = 0.0
            for s in range(num_samples):
                mean_x += center[k, s, t, 0]
                mean_y += center[k, s, t, 1]
                ex += cos[k, s, t]
                ey += sin[k, s, t]
            mean_x, mean_y, ex, ey = mean_x / num_samples, mean_y / num_samples, ex / num_samples, ey / num_samples
            norm = max(math.hypot(ex, ey), 1e-9)
            ex, ey = ex / norm, ey / norm
            spread2, alignment, v_max = 0.0, np.inf, 0.0
            for s in range(num_samples):
                ox, oy = center[k, s, t, 0] - mean_x, center[k, s, t, 1] - mean_y
                spread2 = max(spread2, ox * ox + oy * oy)
                alignment = min(alignment, cos[k, s, t] * ex + sin[k, s, t] * ey)
                v_max = max(v_max, speed[k, s, t])
            spread = math.sqrt(spread2)
            chord = math.sqrt(max(2.0 - 2.0 * alignment, 0.0))
            row, step = kp[k], tidx[t]
            for a in range(num_agents):
                if not active[row, step, a]:
                    continue
                rx, ry = agent_xy[row, step, a, 0] - mean_x, agent_xy[row, step, a, 1] - mean_y
                dist = math.sqrt(rx * rx + ry * ry)
                if dist <= spread + ego_radius + radius[a]:
                    hits[0, m_hit], hits[1, m_hit], hits[2, m_hit] = k, t, a
                    m_hit += 1
                if t % stride:
                    continue
                x, y = rx * ex + ry * ey, ry * ex - rx * ey
                eps = spread + dist * chord
                closing = (v_max - (agent_velocity[row, step, a, 0] * ex + agent_velocity[row, step, a, 1] * ey)
                           + agent_speed[row, step, a] * chord)
                if (x + eps > 0.0 and abs(y) - eps < half_width + radius[a] + lateral_margin
                        and x - eps - half_length - radius[a] < max(closing, 0.0) * time_hi):
                    hits[3, m_close], hits[4, m_close], hits[5, m_close] = k, t, a
                    m_close += 1
    collision = (hits[0, :m_hit], hits[1, :m_hit], hits[2, :m_hit])
    return collision, (hits[3, :m_close], hits[4, :m_close], hits[5, :m_close])


@njit(cache=True)
def collisions(triples, tidx, kp, ego, agents, raster, length, width, stopped_speed, cos_behind, graded, depth_scale,
               dt):
    """No-at-fault-collision term and time [s] of the first counted at-fault collision, both (K S,), over the
    broad-phase ``triples`` (k, t, a).

    Every (triple, sample) whose boxes touch (circle pre-test, then SAT depth p >= 0) is classified in nuPlan's
    order: stopped ego (not at fault); stopped track (at fault); track behind the rear axle (angle > acos
    ``cos_behind``, not at fault); the front bumper segment touches it (at fault); lateral (at fault iff the
    ego box is MULTIPLE_LANES or NON_DRIVABLE). A track is ignored by a candidate from its first not-at-fault
    collision on; each counted collision scores the agent's floor φ, graded φ + (1 - φ) exp(-p / σ_p).
    """
    k_of, t_of, a_of = triples
    center, rear_x, rear_y, cos, sin, speed = ego
    agent_xy, agent_heading, agent_speed = agents[0], agents[1], agents[3]
    agent_length, agent_width, radius, static, floor = agents[5], agents[6], agents[7], agents[8], agents[9]
    num_anchors, num_samples, num_times = speed.shape
    num_agents = len(radius)
    half_length, half_width = 0.5 * length, 0.5 * width
    ego_radius = 0.5 * math.hypot(length, width)
    score = np.ones(num_anchors * num_samples)
    first = np.full(num_anchors * num_samples, np.inf)
    polygons = np.empty((4, raster[1].shape[1]), np.int64)  # scratch of box_area_flags
    # the touching pairs (candidate, agent, step, at fault, value), then the ignore rule over them
    size = len(k_of) * num_samples
    hit_key, hit_t = np.empty(size, np.int64), np.empty(size, np.int64)
    hit_fault, hit_value = np.empty(size, np.bool_), np.empty(size)
    m = 0
    for i in range(len(k_of)):
        k, t, a = k_of[i], t_of[i], a_of[i]
        row, step = kp[k], tidx[t]
        ax, ay = agent_xy[row, step, a, 0], agent_xy[row, step, a, 1]
        cb, sb = math.cos(agent_heading[row, step, a]), math.sin(agent_heading[row, step, a])
        hla, hwa = 0.5 * agent_length[a], 0.5 * agent_width[a]
        reach = ego_radius + radius[a]
        stopped_track = static[a] or agent_speed[row, step, a] <= stopped_speed
        for s in range(num_samples):
            cx, cy = center[k, s, t, 0], center[k, s, t, 1]
            dx, dy = ax - cx, ay - cy
            if dx * dx + dy * dy > reach * reach:
                continue
            c, sn = cos[k, s, t], sin[k, s, t]
            depth = overlap_depth(cx, cy, c, sn, half_length, half_width, ax, ay, cb, sb, hla, hwa)
            if depth < 0.0:  # touching counts (shapely "intersects")
                continue
            if speed[k, s, t] <= stopped_speed:
                fault = False
            elif stopped_track:
                fault = True
            else:
                rx, ry = ax - rear_x[k, s, t], ay - rear_y[k, s, t]
                if rx * c + ry * sn < cos_behind * math.hypot(rx, ry):  # behind the rear axle
                    fault = False
                else:
                    bx, by = cx + half_length * c, cy + half_length * sn  # front bumper centre, half width to the left
                    wx, wy = half_width * -sn, half_width * c
                    fault = segment_touches_box(bx + wx, by + wy, bx - wx, by - wy, ax, ay, cb, sb, hla, hwa)
                    if not fault:  # lateral: at fault only between lanes or off the drivable area
                        multiple, off_road = box_area_flags(cx, cy, c, sn, half_length, half_width, raster,
                                                            polygons)
                        fault = multiple or off_road
            hit_key[m] = (k * num_samples + s) * num_agents + a
            hit_t[m], hit_fault[m] = t, fault
            hit_value[m] = floor[a] + (1.0 - floor[a]) * math.exp(-depth / depth_scale) if graded else floor[a]
            m += 1
    cleared = np.full(num_anchors * num_samples * num_agents, num_times)
    for j in range(m):
        if not hit_fault[j]:
            cleared[hit_key[j]] = min(cleared[hit_key[j]], hit_t[j])
    for j in range(m):
        if hit_fault[j] and hit_t[j] < cleared[hit_key[j]]:
            cand = hit_key[j] // num_agents
            score[cand] = min(score[cand], hit_value[j])
            first[cand] = min(first[cand], hit_t[j] * dt)
    return score, first


@njit(cache=True)
def ttc_discrete(triples, tidx, num_offsets, kp, shifted, ego, exposed, agents, length, width, stopped_speed,
                 cos_ahead, cos_behind):
    """PDM's binary TTC (K S,) over broad-phase ``triples`` (k, n, a) of slots n = t J + j: the ego box at step t
    moved ahead by look-ahead j (centres ``shifted`` (K, S, N, 2)) touching the agent at step tidx[n] counts if
    the ego moves (|v| >= ``stopped_speed``) and the agent is ahead (angle < acos ``cos_ahead``) or, while
    ``exposed`` (K, S, T+1), not behind; a track of a touch that does not count is ignored from that slot on."""
    k_of, n_of, a_of = triples
    rear_x, rear_y, cos, sin, speed = ego[1], ego[2], ego[3], ego[4], ego[5]
    agent_xy, agent_heading, agent_length, agent_width, radius = agents[0], agents[1], agents[5], agents[6], agents[7]
    num_anchors, num_samples, num_times = speed.shape
    num_agents = len(radius)
    half_length, half_width = 0.5 * length, 0.5 * width
    ego_radius = 0.5 * math.hypot(length, width)
    size = len(k_of) * num_samples
    hit_key, hit_n, hit_counts = np.empty(size, np.int64), np.empty(size, np.int64), np.empty(size, np.bool_)
    m = 0
    for i in range(len(k_of)):
        k, n, a = k_of[i], n_of[i], a_of[i]
        t = n // num_offsets
        row, step = kp[k], tidx[n]
        ax, ay = agent_xy[row, step, a, 0], agent_xy[row, step, a, 1]
        cb, sb = math.cos(agent_heading[row, step, a]), math.sin(agent_heading[row, step, a])
        hla, hwa = 0.5 * agent_length[a], 0.5 * agent_width[a]
        reach = ego_radius + radius[a]
        for s in range(num_samples):
            cx, cy = shifted[k, s, n, 0], shifted[k, s, n, 1]
            dx, dy = ax - cx, ay - cy
            if dx * dx + dy * dy > reach * reach:
                continue
            c, sn = cos[k, s, t], sin[k, s, t]
            if overlap_depth(cx, cy, c, sn, half_length, half_width, ax, ay, cb, sb, hla, hwa) < 0.0:
                continue
            if speed[k, s, t] < stopped_speed:
                continue
            rx, ry = ax - rear_x[k, s, t], ay - rear_y[k, s, t]
            along, dist = rx * c + ry * sn, math.hypot(rx, ry)
            hit_key[m] = (k * num_samples + s) * num_agents + a
            hit_n[m] = n
            hit_counts[m] = along > cos_ahead * dist or (exposed[k, s, t] and not along < cos_behind * dist)
            m += 1
    cleared = np.full(num_anchors * num_samples * num_agents, num_times * num_offsets)
    for j in range(m):
        if not hit_counts[j]:
            cleared[hit_key[j]] = min(cleared[hit_key[j]], hit_n[j])
    ttc = np.ones(num_anchors * num_samples)
    for j in range(m):
        if hit_counts[j] and hit_n[j] < cleared[hit_key[j]]:
            ttc[hit_key[j] // num_agents] = 0.0
    return ttc


@njit(cache=True)
def ttc_continuous(triples, tidx, kp, ego, agents, length, width, lateral_margin, time_lo, time_hi, stride):
    """Continuous TTC (K S,): min over the ``triples`` (k, t, a) with t = 0 mod ``stride`` and over samples of
    q = 1 - α ω (1 - h((τ - τ_lo) / (τ_hi - τ_lo))) (module docstring of ``score``), 1 without any."""
    k_of, t_of, a_of = triples
    center, cos, sin, speed = ego[0], ego[3], ego[4], ego[5]
    agent_xy, agent_heading, agent_velocity = agents[0], agents[1], agents[2]
    agent_length, agent_width, radius = agents[5], agents[6], agents[7]
    num_anchors, num_samples, _ = speed.shape
    half_length, half_width = 0.5 * length, 0.5 * width
    ttc = np.ones(num_anchors * num_samples)
    for i in range(len(k_of)):
        k, t, a = k_of[i], t_of[i], a_of[i]
        if t % stride:
            continue
        row, step = kp[k], tidx[t]
        ax, ay = agent_xy[row, step, a, 0], agent_xy[row, step, a, 1]
        vx, vy = agent_velocity[row, step, a, 0], agent_velocity[row, step, a, 1]
        ca, sa = math.cos(agent_heading[row, step, a]), math.sin(agent_heading[row, step, a])
        hla, hwa = 0.5 * agent_length[a], 0.5 * agent_width[a]
        for s in range(num_samples):
            c, sn = cos[k, s, t], sin[k, s, t]
            rx, ry = ax - center[k, s, t, 0], ay - center[k, s, t, 1]
            x = rx * c + ry * sn  # agent centre in the ego box frame
            if x <= 0.0:  # not ahead of the ego centre: α = 0, q = 1
                continue
            y = ry * c - rx * sn
            if abs(y) - half_width - radius[a] >= lateral_margin:  # e_lat <= r_a: outside the corridor, q = 1
                continue
            cos_rel, sin_rel = abs(c * ca + sn * sa), abs(sn * ca - c * sa)
            extent_lon = hla * cos_rel + hwa * sin_rel  # agent's half extent along / across the ego
            extent_lat = hla * sin_rel + hwa * cos_rel
            clearance = abs(y) - half_width - extent_lat
            if clearance >= lateral_margin:  # outside the corridor: ω = 0, q = 1
                continue
            gap = x - half_length - extent_lon
            corridor = min(max(1.0 - clearance / lateral_margin, 0.0), 1.0)
            ahead = min(max(x / (half_length + extent_lon), 0.0), 1.0)
            closing = speed[k, s, t] - (vx * c + vy * sn)
            tau = max(gap, 0.0) / closing if closing > 0.0 else np.inf
            u = min(max((tau - time_lo) / (time_hi - time_lo), 0.0), 1.0)
            cand = k * num_samples + s
            ttc[cand] = min(ttc[cand], 1.0 - ahead * corridor * (1.0 - u * u * (3.0 - 2.0 * u)))
    return ttc
