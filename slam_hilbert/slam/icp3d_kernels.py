"""Compiled loop of the 3D front end: the plane through each new map point's neighbours
(same results as ``icp3d.plane_normals``'s NumPy path up to rounding, and the normal's
sign, which point-to-plane ICP does not see)."""

from __future__ import annotations

import numpy as np

from .._jit import jit


@jit
def plane_fits(points, neighbours):  # pragma: no cover - compiled
    """Unit normals ``(N, 3)`` and planarity ``(N,)`` (1 − λ₀/λ₁ of the neighbours'
    covariance, clipped to [0, 1]) of each row's neighbours ``(N, k)`` (rows of
    ``points``): the covariance's eigenvalues in closed form (the trigonometric solution
    of the symmetric 3 × 3 case), the normal as the largest cross product of two rows of
    C − λ₀ I."""
    n, k = neighbours.shape
    normals = np.zeros((n, 3))
    planarity = np.zeros(n)
    c = np.empty((3, 3))
    m = np.empty(3)
    for i in range(n):
        m[:] = 0.0
        for j in range(k):
            for a in range(3):
                m[a] += points[neighbours[i, j], a]
        m /= k
        c[:, :] = 0.0
        for j in range(k):
            p = neighbours[i, j]
            for a in range(3):
                da = points[p, a] - m[a]
                for b in range(a, 3):
                    c[a, b] += da * (points[p, b] - m[b])
        for a in range(3):
            for b in range(a, 3):
                c[a, b] /= k
                c[b, a] = c[a, b]
        q = (c[0, 0] + c[1, 1] + c[2, 2]) / 3.0
        off = c[0, 1] ** 2 + c[0, 2] ** 2 + c[1, 2] ** 2
        diag = (c[0, 0] - q) ** 2 + (c[1, 1] - q) ** 2 + (c[2, 2] - q) ** 2
        s = np.sqrt((diag + 2.0 * off) / 6.0)
        normals[i, 2] = 1.0
        if s <= 1e-300:  # all eigenvalues equal: no plane
            continue
        det = ((c[0, 0] - q) * ((c[1, 1] - q) * (c[2, 2] - q) - c[1, 2] ** 2)
               - c[0, 1] * (c[0, 1] * (c[2, 2] - q) - c[1, 2] * c[0, 2])
               + c[0, 2] * (c[0, 1] * c[1, 2] - (c[1, 1] - q) * c[0, 2]))
        r = min(1.0, max(-1.0, det / (2.0 * s**3)))
        phi = np.arccos(r) / 3.0
        largest = q + 2.0 * s * np.cos(phi)
        smallest = q + 2.0 * s * np.cos(phi + 2.0 * np.pi / 3.0)
        middle = 3.0 * q - largest - smallest
        planarity[i] = min(1.0, max(0.0, 1.0 - smallest / max(middle, 1e-12)))
        for a in range(3):
            c[a, a] -= smallest  # its null space is the normal
        best = 0.0
        for a, b in ((0, 1), (0, 2), (1, 2)):
            x = c[a, 1] * c[b, 2] - c[a, 2] * c[b, 1]
            y = c[a, 2] * c[b, 0] - c[a, 0] * c[b, 2]
            z = c[a, 0] * c[b, 1] - c[a, 1] * c[b, 0]
            norm = np.sqrt(x * x + y * y + z * z)
            if norm > best:
                best = norm
                normals[i, 0], normals[i, 1], normals[i, 2] = x / norm, y / norm, z / norm
    return normals, planarity


@jit
def point_to_plane_system(P, dist, idx, points, normals, planarity, scale2,
                          point_weight):  # pragma: no cover - compiled
    """The Gauss–Newton system of one ICP iteration (as ``icp3d.register``'s NumPy path):
    for the matched points (finite ``dist``) the point-to-plane residual r = (p − q)·n,
    its row J = [p × n, n], weighted by Geman–McClure times the target's planarity; and,
    with ``point_weight`` > 0, the point-to-point residual e = p − q, rows [−[p]ₓ, I],
    weighted by Geman–McClure on |e| times (1 − planarity) times ``point_weight`` ×
    (1 − α) / α, α the matched points' mean planarity (GenZ-ICP's share of planar
    correspondences). Returns (H, g, the weighted rms of r, the number matched)."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    wsum = 0.0
    wr2 = 0.0
    matched = 0
    planar = 0.0
    for i in range(P.shape[0]):
        if not np.isfinite(dist[i]):
            continue
        matched += 1
        q = idx[i]
        planar += planarity[q]
        nx, ny, nz = normals[q, 0], normals[q, 1], normals[q, 2]
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        r = (px - points[q, 0]) * nx + (py - points[q, 1]) * ny + (pz - points[q, 2]) * nz
        J[0], J[1], J[2] = py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx
        J[3], J[4], J[5] = nx, ny, nz
        w = scale2 / (scale2 + r * r) ** 2 * planarity[q]
        for a in range(6):
            wa = w * J[a]
            g[a] += wa * r
            for b in range(a, 6):
                H[a, b] += wa * J[b]
        wsum += w + 1e-12
        wr2 += (w + 1e-12) * r * r
    if point_weight > 0.0 and matched:
        alpha = max(planar / matched, 1e-3)
        scale = point_weight * (1.0 - alpha) / alpha
        for i in range(P.shape[0]):
            if not np.isfinite(dist[i]):
                continue
            q = idx[i]
            px, py, pz = P[i, 0], P[i, 1], P[i, 2]
            ex, ey, ez = px - points[q, 0], py - points[q, 1], pz - points[q, 2]
            e2 = ex * ex + ey * ey + ez * ez
            w = scale * scale2 / (scale2 + e2) ** 2 * (1.0 - planarity[q])
            if w <= 0.0:
                continue
            # Jᵀ J = [[|p|²I − p pᵀ, [p]ₓ], [−[p]ₓ, I]], Jᵀ e = [p × e, e]
            pp = px * px + py * py + pz * pz
            H[0, 0] += w * (pp - px * px)
            H[0, 1] -= w * px * py
            H[0, 2] -= w * px * pz
            H[1, 1] += w * (pp - py * py)
            H[1, 2] -= w * py * pz
            H[2, 2] += w * (pp - pz * pz)
            # [p]ₓ = [[0, −pz, py], [pz, 0, −px], [−py, px, 0]] (rows ω, columns v)
            H[0, 4] -= w * pz
            H[0, 5] += w * py
            H[1, 3] += w * pz
            H[1, 5] -= w * px
            H[2, 3] -= w * py
            H[2, 4] += w * px
            H[3, 3] += w
            H[4, 4] += w
            H[5, 5] += w
            g[0] += w * (py * ez - pz * ey)
            g[1] += w * (pz * ex - px * ez)
            g[2] += w * (px * ey - py * ex)
            g[3] += w * ex
            g[4] += w * ey
            g[5] += w * ez
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    rms = np.sqrt(wr2 / wsum) if matched else np.inf
    return H, g, rms, matched
