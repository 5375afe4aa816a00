"""Point-to-plane ICP with a Tukey kernel, compiled: Open3D's `registration_icp`, step for step, without its costs.

`refine.refine_pose` registers a few hundred scan points to a thousand or two model
points in three rounds of a few iterations each, and a bracket's scan refines some
sixty hypotheses. Open3D's ICP took 2.5-4 ms a call there, a fifth of the scan, most
of it in its nearest-neighbour search, which allocates for every query. This is the
same algorithm as Open3D 0.20's `RegistrationICP` with
`TransformationEstimationPointToPlane(TukeyLoss(k))`, in one compiled call:

1. the source (scan points) is moved by the initial transformation, and each point is
   paired with the nearest target (model) point within the correspondence distance;
   fitness is the share of source points paired, inlier RMSE their distances' RMS;
2. each iteration solves the normal equations of the point-to-plane residuals
   ``(s - t) . n_t``, each weighted by Tukey's biweight ``(1 - (r / k)^2)^2`` (0 beyond
   ``k``), for a small motion (ZYX angles, then a translation), applies it, and pairs
   again;
3. it stops after `iterations`, once fitness and RMSE both change by less than
   `converged` (absolute, as Open3D's "relative" criteria are), or with fewer than six
   pairs (Open3D's update is then the identity).

Where the pairs observe every motion, its poses are Open3D's to 1e-11 mm. Where they
do not (a flat face lets the part slide along it, a bolt's shank turn about its axis),
the normal equations are singular but for rounding, and Open3D's LDLT solve moved the
part along those directions by whatever the rounding gave, up to millimetres; here the
least-norm solution does not move along them (`OBSERVED_RCOND`), and `refine.guard_translation`
keeps the rough pose there as before. Of the bracket's refinements on six pile scans,
one in twenty ended elsewhere than Open3D's, nearly all hypotheses that fit poorly.

The nearest point within the distance is found on a uniform grid of the target whose
cells are no smaller than the distance (the 27 cells round a point hold every target
point within reach), built once per call; the search starts from the point's partner
of the iteration before and passes over the cells lying farther than it (1.4 times
faster on the bracket's calls, the same pairs). The sums run in the source's order on
one thread: the same input gives the same pose, whatever the thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The target grid has at most this many cells along an axis: cells grow past the correspondence distance for a
# large part rather than the grid growing past memory.
GRID_CELLS_MAX = 48
# A motion's direction whose normal-equation eigenvalue is below this share of the largest is not observed by the
# pairs (a flat face lets the part slide along it): the update does not move along it.
OBSERVED_RCOND = 1e-10


def point_to_plane_icp(source: np.ndarray, target: np.ndarray, normals: np.ndarray, distance: float,
                       init: np.ndarray, kernel: float, converged: float,
                       iterations: int) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Register `source` (N, 3) to `target` (M, 3) with its `normals` (M, 3), from `init` (4, 4).

    Parameters
    ----------
    source, target, normals : ndarray
    distance : float
        Correspondence distance: pairs farther apart do not count.
    init : (4, 4) ndarray
        The source -> target transformation to start from.
    kernel : float
        Tukey's ``k``: residuals beyond it weigh nothing.
    converged : float
        The iterations end once fitness and inlier RMSE change by less than this...
    iterations : int
        ...or after this many.

    Returns
    -------
    transformation : (4, 4) ndarray
        `init` where either side has no points.
    fitness : float
        Share of the source paired at the end.
    rmse : float
        RMS distance of those pairs (0 if none).
    pairs : (P, 2) ndarray of int
        (source index, target index) of each pair, in source order.
    """
    source = np.ascontiguousarray(source, np.float64)
    target = np.ascontiguousarray(target, np.float64)
    normals = np.ascontiguousarray(normals, np.float64)
    if len(source) == 0 or len(target) == 0:    # nothing to pair: the start, as Open3D gives it back
        return np.array(init, np.float64), 0.0, 0.0, np.zeros((0, 2), np.int64)
    transformation, fitness, rmse, pairs = _icp(source, target, normals, float(distance),
                                                np.ascontiguousarray(init, np.float64), float(kernel),
                                                float(converged), int(iterations), GRID_CELLS_MAX)
    return transformation, fitness, rmse, pairs


class PointGrid:
    """A uniform grid of fixed points (a model's surface, in its own frame), built once, for the distance from
    each of many query points to its nearest point within a radius no larger than the grid's cell.

    Parameters
    ----------
    points : (M, 3) ndarray
    cell_mm : float
        The least cell size, the largest radius the grid answers for (cells grow past it for a large part:
        `GRID_CELLS_MAX`).
    """

    def __init__(self, points: np.ndarray, cell_mm: float):
        self.points = np.ascontiguousarray(points, np.float64)
        if len(self.points) == 0:
            raise ValueError("PointGrid needs at least one point")
        self.layout = _grid(self.points, float(cell_mm), GRID_CELLS_MAX)
        self.cell_mm = float(self.layout[1])

    def distances(self, queries: np.ndarray, radius: float) -> np.ndarray:
        """(Q,) distance from each of `queries` (Q, 3) to its nearest point, ``inf`` where none lies within
        `radius` (as scipy's ``cKDTree.query`` with ``distance_upper_bound`` has it). Each search starts from the
        nearest point of the query before: queries in an order where neighbours follow each other go faster."""
        if radius > self.cell_mm:
            raise ValueError(f"radius {radius} mm is larger than the grid's cell ({self.cell_mm} mm)")
        return _distances(np.ascontiguousarray(queries, np.float64), self.points, *self.layout, float(radius))


@njit(cache=True, nogil=True)
def _distances(queries, points, low, cell, dims, order, starts, radius):  # pragma: no cover - compiled
    out = np.empty(len(queries))
    guess = -1
    for i in range(len(queries)):
        j, d2 = _nearest(queries[i], points, low, cell, dims, order, starts, radius, guess)
        out[i] = math.sqrt(d2) if j >= 0 else np.inf
        if j >= 0:
            guess = j
    return out


@njit(cache=True, nogil=True)
def _grid(points, cell_min, cells_max):  # pragma: no cover - compiled
    """A uniform grid of `points`: its origin, cell size, cell counts, the points sorted by cell, and where each
    cell's run starts in that order (cells in x-major order, one more entry at the end)."""
    low = np.empty(3)
    high = np.empty(3)
    for a in range(3):
        low[a] = points[:, a].min()
        high[a] = points[:, a].max()
    extent = max(high[0] - low[0], high[1] - low[1], high[2] - low[2])
    cell = max(cell_min, extent / cells_max, 1e-9)
    dims = np.empty(3, np.int64)
    for a in range(3):
        dims[a] = int((high[a] - low[a]) / cell) + 1
    n = len(points)
    keys = np.empty(n, np.int64)
    for i in range(n):
        ix = int((points[i, 0] - low[0]) / cell)
        iy = int((points[i, 1] - low[1]) / cell)
        iz = int((points[i, 2] - low[2]) / cell)
        keys[i] = (ix * dims[1] + iy) * dims[2] + iz
    order = np.argsort(keys, kind="mergesort")
    starts = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    for i in range(n):
        starts[keys[i] + 1] += 1
    for c in range(1, len(starts)):
        starts[c] += starts[c - 1]
    return low, cell, dims, order, starts


@njit(cache=True, nogil=True)
def _nearest(p, points, low, cell, dims, order, starts, radius, guess):  # pragma: no cover - compiled
    """Index of the grid's point nearest `p` within `radius` (-1 if none) and its squared distance; of equal
    distances, the lowest index. The cells are no smaller than `radius`: the 27 round `p`'s own hold every point
    within it. A cell lying farther from `p` than the nearest point found so far is passed over, and the search
    starts from `guess` (the point's last partner; -1: none), which is mostly near the nearest."""
    best, best_d2 = -1, radius * radius
    if guess >= 0:
        dx, dy, dz = p[0] - points[guess, 0], p[1] - points[guess, 1], p[2] - points[guess, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best_d2:
            best, best_d2 = guess, d2
    cx = int(math.floor((p[0] - low[0]) / cell))
    cy = int(math.floor((p[1] - low[1]) / cell))
    cz = int(math.floor((p[2] - low[2]) / cell))
    for ix in range(max(cx - 1, 0), min(cx + 2, dims[0])):
        gx = max(low[0] + ix * cell - p[0], 0.0, p[0] - low[0] - (ix + 1) * cell)
        for iy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
            gy = max(low[1] + iy * cell - p[1], 0.0, p[1] - low[1] - (iy + 1) * cell)
            for iz in range(max(cz - 1, 0), min(cz + 2, dims[2])):
                gz = max(low[2] + iz * cell - p[2], 0.0, p[2] - low[2] - (iz + 1) * cell)
                if gx * gx + gy * gy + gz * gz > best_d2:
                    continue            # no point of this cell is nearer than the best so far
                c = (ix * dims[1] + iy) * dims[2] + iz
                for k in range(starts[c], starts[c + 1]):
                    j = order[k]
                    dx, dy, dz = p[0] - points[j, 0], p[1] - points[j, 1], p[2] - points[j, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < best_d2 or (d2 == best_d2 and best >= 0 and j < best):
                        best, best_d2 = j, d2
    return best, best_d2


@njit(cache=True, nogil=True)
def _pair(moved, target, grid, distance, pairs, partner):  # pragma: no cover - compiled
    """Pair each moved source point with its nearest target point within `distance` (into `pairs`, (N, 2)), its
    last partner (`partner`, -1: none) the first guess, and `partner` updated; return the count, the fitness and
    the inlier RMSE."""
    low, cell, dims, order, starts = grid
    count, error2 = 0, 0.0
    for i in range(len(moved)):
        j, d2 = _nearest(moved[i], target, low, cell, dims, order, starts, distance, partner[i])
        partner[i] = j
        if j >= 0:
            pairs[count, 0] = i
            pairs[count, 1] = j
            error2 += d2
            count += 1
    rmse = math.sqrt(error2 / count) if count else 0.0
    return count, count / len(moved), rmse


@njit(cache=True, nogil=True)
def _solve(jtj, rhs):  # pragma: no cover - compiled
    """The least-norm solution of ``jtj x = rhs`` (`jtj` symmetric, positive semi-definite): no motion along a
    direction the pairs do not observe (eigenvalue below `OBSERVED_RCOND` of the largest)."""
    values, vectors = np.linalg.eigh(jtj)
    x = np.zeros(6)
    top = values[-1]
    if top <= 0.0:
        return x
    for k in range(6):
        if values[k] > OBSERVED_RCOND * top:
            x += (vectors[:, k] @ rhs / values[k]) * vectors[:, k]
    return x


@njit(cache=True, nogil=True)
def _motion(x):  # pragma: no cover - compiled
    """The (4, 4) motion of a 6-vector (ZYX angles about x, y, z; translation): Rz(x2) Ry(x1) Rx(x0), then t."""
    ca, sa = math.cos(x[0]), math.sin(x[0])
    cb, sb = math.cos(x[1]), math.sin(x[1])
    cg, sg = math.cos(x[2]), math.sin(x[2])
    m = np.eye(4)
    m[0, 0], m[0, 1], m[0, 2] = cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa
    m[1, 0], m[1, 1], m[1, 2] = sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa
    m[2, 0], m[2, 1], m[2, 2] = -sb, cb * sa, cb * ca
    m[0, 3], m[1, 3], m[2, 3] = x[3], x[4], x[5]
    return m


@njit(cache=True, nogil=True)
def _moved(points, m):  # pragma: no cover - compiled
    out = np.empty_like(points)
    for i in range(len(points)):
        for a in range(3):
            out[i, a] = m[a, 0] * points[i, 0] + m[a, 1] * points[i, 1] + m[a, 2] * points[i, 2] + m[a, 3]
    return out


@njit(cache=True, nogil=True)
def _icp(source, target, normals, distance, init, kernel, converged, iterations,
         cells_max):  # pragma: no cover - compiled
    grid = _grid(target, distance, cells_max)
    pairs = np.empty((len(source), 2), np.int64)
    partner = np.full(len(source), -1, np.int64)
    transformation = init.copy()
    moved = _moved(source, init)
    count, fitness, rmse = _pair(moved, target, grid, distance, pairs, partner)
    jtj = np.empty((6, 6))
    jtr = np.empty(6)
    row = np.empty(6)
    for _ in range(iterations):
        if count < 6:
            break
        jtj[:] = 0.0
        jtr[:] = 0.0
        for k in range(count):
            i, j = pairs[k, 0], pairs[k, 1]
            s0, s1, s2 = moved[i, 0], moved[i, 1], moved[i, 2]
            n0, n1, n2 = normals[j, 0], normals[j, 1], normals[j, 2]
            r = (s0 - target[j, 0]) * n0 + (s1 - target[j, 1]) * n1 + (s2 - target[j, 2]) * n2
            e = abs(r)
            if e > kernel:
                continue
            q = 1.0 - (e / kernel) ** 2
            w = q * q
            row[0], row[1], row[2] = s1 * n2 - s2 * n1, s2 * n0 - s0 * n2, s0 * n1 - s1 * n0
            row[3], row[4], row[5] = n0, n1, n2
            for a in range(6):
                wa = w * row[a]
                jtr[a] += wa * r
                for b in range(6):
                    jtj[a, b] += wa * row[b]
        update = _motion(_solve(jtj, -jtr))
        transformation = update @ transformation
        moved = _moved(moved, update)
        before_fitness, before_rmse = fitness, rmse
        count, fitness, rmse = _pair(moved, target, grid, distance, pairs, partner)
        if abs(before_fitness - fitness) < converged and abs(before_rmse - rmse) < converged:
            break
    return transformation, fitness, rmse, pairs[:count].copy()
