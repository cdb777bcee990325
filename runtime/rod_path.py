"""Waypoint paths for the rod over its SE(2) configuration, used to leave CBF-QP deadlocks.

The pair is a rigid rod of length L: centre c = (p₁ + p₂)/2 [m] and heading
θ = atan2(d_y, d_x), d = p₁ − p₂, so p₁,₂ = c ± (L/2)(cos θ, sin θ). `plan` runs A* on a
lattice over (c_x, c_y, θ) with step RESOLUTION [m] and N_THETA headings; a move costs the
distance it makes the agents travel, √(Δc² + (L/2·Δθ)²) [m], times a penalty that grows as
the rod's clearance (minimum over points along it of ‖point − q‖ − r) falls below the
preferred clearance; configurations whose clearance is ≤ 0 are blocked. The heuristic is the
same metric without obstacles, so it is admissible.

The lattice spans the starts, the goals and the obstacles near them (`search_region`), so the
search scales with the obstacles near the team, not with all of them. An obstacle whose disc
stays farther than reach + the preferred clearance from the lattice's box cannot change a step
factor inside it: every rod point of a node lies within `reach` of the node's centre, so its
clearance to that obstacle is at least the preferred one, where the factor is 1. Leaving it out
changes nothing the search sees: the lattice, the factors and the path are those of the field
without it, bit for bit. A larger box would not find a path this one misses either: its
boundary lies MARGIN (> reach) beyond every kept disc and farther than reach from every other,
so the boundary's nodes are all free and join each other; a start and a goal that both reach
the boundary are joined through it, and one that does not is enclosed by obstacles inside.
(For a formation whose reach exceeds MARGIN the boundary may be blocked, as it was before.)

The path only replaces the nominal velocity; the CBF-QP still filters every step.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

RESOLUTION = 0.1  # lattice step of the rod centre [m]
N_THETA = 36  # headings (10° apart)
ROD_SAMPLES = 11  # points along the rod checked for clearance (agents included)
PENALTY = 20.0  # cost multiplier at zero clearance [-]
LOOKAHEAD = 3  # waypoints ahead the follower aims at
ESCAPE_DISTANCE = 0.5  # rod-centre travel that counts a deadlock as resolved [m]
MARGIN = 1.5  # lattice extends this far beyond starts, goals and obstacles [m]


def config_of(phi: np.ndarray) -> tuple[float, float, float]:
    c = 0.5 * (phi[0:2] + phi[2:4])
    d = phi[0:2] - phi[2:4]
    return float(c[0]), float(c[1]), math.atan2(d[1], d[0])


def phi_of(cx: np.ndarray, cy: np.ndarray, theta: np.ndarray, length: float) -> np.ndarray:
    """Agent positions (…, 4) of rod configurations."""
    hx, hy = 0.5 * length * np.cos(theta), 0.5 * length * np.sin(theta)
    return np.stack([cx + hx, cy + hy, cx - hx, cy - hy], axis=-1)


def clearance(cx, cy, theta, obstacles: np.ndarray, length: float) -> np.ndarray:
    """Minimum over rod points and obstacles of ‖point − q‖ − r [m], broadcast over inputs."""
    s = np.linspace(-0.5 * length, 0.5 * length, ROD_SAMPLES)
    px = np.asarray(cx)[..., None] + s * np.cos(theta)[..., None]
    py = np.asarray(cy)[..., None] + s * np.sin(theta)[..., None]
    best = np.full(np.broadcast(px, py).shape[:-1], np.inf)
    for qx, qy, r in obstacles:
        best = np.minimum(best, (np.hypot(px - qx, py - qy) - r).min(axis=-1))
    return best


def box(points: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) [m]: the box of `points` (K, 2) and the obstacles' centres, widened by MARGIN
    and the largest radius."""
    pts, radius = np.vstack([points, obstacles[:, :2]]), obstacles[:, 2].max(initial=0.0)
    return pts.min(axis=0) - MARGIN - radius, pts.max(axis=0) + MARGIN + radius


def search_region(points: np.ndarray, obstacles: np.ndarray, reach: float,
                  preferred_clearance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lattice's box (lo, hi) [m] and the obstacles (rows of `obstacles`, in order) that can
    matter in it (module docstring): the `box` of `points` (the agents' starts and goals) and of
    the kept obstacles, keeping every obstacle whose disc comes within `reach` +
    `preferred_clearance` of it, until no more come in."""
    centres, radii = obstacles[:, :2], obstacles[:, 2]
    kept = np.zeros(len(obstacles), dtype=bool)
    while True:
        lo, hi = box(points, obstacles[kept])
        outside = np.maximum(np.maximum(lo - centres, centres - hi), 0.0)  # per axis, to the box [m]
        near = np.hypot(outside[:, 0], outside[:, 1]) - radii < reach + preferred_clearance
        if not (near & ~kept).any():
            return lo, hi, obstacles[kept]
        kept |= near


def plan(phi: np.ndarray, goal: np.ndarray, obstacles: np.ndarray, length: float,
         preferred_clearance: float) -> np.ndarray | None:
    """Waypoints (K × 4, agent positions) from φ to the goal, or None if none exists."""
    start, target = config_of(phi), config_of(goal)
    lo, hi, obstacles = search_region(np.vstack([phi.reshape(2, 2), goal.reshape(2, 2)]), obstacles,
                                      0.5 * length, preferred_clearance)
    xs = np.arange(lo[0], hi[0] + RESOLUTION, RESOLUTION)
    ys = np.arange(lo[1], hi[1] + RESOLUTION, RESOLUTION)
    ths = np.arange(N_THETA) * (2 * math.pi / N_THETA)
    nx, ny, nt = len(xs), len(ys), N_THETA
    clr = clearance(xs[:, None, None], ys[None, :, None], ths[None, None, :], obstacles, length)
    step_factor = np.where(clr <= 0, np.inf,
                           1.0 + PENALTY * np.clip(1.0 - clr / preferred_clearance, 0.0, 1.0)).ravel()
    chain = lattice_astar(step_factor, (nx, ny, nt), lo, start, target, 0.5 * length)
    if chain is None:
        return None
    idx = np.array(chain)
    cx, cy = xs[idx // (ny * nt)], ys[(idx // nt) % ny]
    theta = np.unwrap(ths[idx % nt])
    path = phi_of(cx, cy, theta, length)
    path[0], path[-1] = phi, goal
    return path


def lattice_astar(step_factor: np.ndarray, dims: tuple[int, int, int], lo: np.ndarray, start, goal,
                  radius: float) -> list[int] | None:
    """A* over the (x, y, θ) lattice of `dims` (origin `lo`, steps RESOLUTION and 2π/N_THETA) from
    the node nearest config `start` to the node nearest `goal`, (x [m], y [m], θ [rad]). A move to
    a neighbour costs √(Δx² + Δy² + (radius·Δθ)²) [m] times the target's `step_factor` (flat, inf:
    blocked); the heuristic is that metric without the factor. The node chain, or None."""
    nx, ny, nt = dims

    def node(c):
        i = int(np.clip(round((c[0] - lo[0]) / RESOLUTION), 0, nx - 1))
        j = int(np.clip(round((c[1] - lo[1]) / RESOLUTION), 0, ny - 1))
        k = round(c[2] / (2 * math.pi / N_THETA)) % nt
        return (i * ny + j) * nt + k

    dth = 2 * math.pi / N_THETA
    moves = [(di, dj, dk, math.sqrt((di * RESOLUTION) ** 2 + (dj * RESOLUTION) ** 2 + (dk * dth * radius) ** 2))
             for di in (-1, 0, 1) for dj in (-1, 0, 1) for dk in (-1, 0, 1) if (di, dj, dk) != (0, 0, 0)]
    s, g = node(start), node(goal)
    gi, gj, gk = g // (ny * nt), (g // nt) % ny, g % nt

    def heuristic(i, j, k):
        dk = abs(k - gk) % nt
        dk = min(dk, nt - dk)
        return math.sqrt(((i - gi) * RESOLUTION) ** 2 + ((j - gj) * RESOLUTION) ** 2 + (dk * dth * radius) ** 2)

    cost = {s: 0.0}
    parent = {s: -1}
    si, sj, sk = s // (ny * nt), (s // nt) % ny, s % nt
    frontier = [(heuristic(si, sj, sk), s)]
    closed = set()
    while frontier:
        _, u = heapq.heappop(frontier)
        if u in closed:
            continue
        if u == g:
            break
        closed.add(u)
        ui, uj, uk = u // (ny * nt), (u // nt) % ny, u % nt
        cu = cost[u]
        for di, dj, dk, step in moves:
            i, j = ui + di, uj + dj
            if not (0 <= i < nx and 0 <= j < ny):
                continue
            k = (uk + dk) % nt
            v = (i * ny + j) * nt + k
            factor = step_factor[v]
            if factor == np.inf or v in closed:
                continue
            cv = cu + step * factor
            if cv < cost.get(v, np.inf):
                cost[v] = cv
                parent[v] = u
                heapq.heappush(frontier, (cv + heuristic(i, j, k), v))
    if g not in parent:
        return None
    chain = [g]
    while parent[chain[-1]] != -1:
        chain.append(parent[chain[-1]])
    chain.reverse()
    return chain


class PathFollower:
    """Nominal velocity along a waypoint path: aim LOOKAHEAD waypoints past the nearest one."""

    def __init__(self, path: np.ndarray, speed: float):
        self.path = path
        self.index = 0
        self.gain = speed / (LOOKAHEAD * RESOLUTION)  # [1/s]
        self.speed_cap = 2.0 * speed  # per agent [m/s]
        self._kd = np.zeros(path.shape[1])

    def nominal(self, phi: np.ndarray) -> np.ndarray:
        ahead = self.path[self.index:self.index + 4 * LOOKAHEAD] - phi
        self.index += int(np.einsum("ij,ij->i", ahead, ahead).argmin())
        target = self.path[min(self.index + LOOKAHEAD, len(self.path) - 1)]
        kd = self._kd
        np.subtract(target, phi, out=kd)
        kd *= self.gain
        for i in range(0, len(kd), 2):  # each agent
            speed = math.hypot(kd[i], kd[i + 1])
            if speed > self.speed_cap:
                kd[i:i + 2] *= self.speed_cap / speed
        return kd
