"""The pose graph as a g2o file (``graph.g2o`` of a run): the common interchange of pose
graphs, which GTSAM (``gtsam.readG2o``), g2o, Ceres' examples and most SLAM tools read.

2D: ``VERTEX_SE2 id x y θ`` and ``EDGE_SE2 i j dx dy dθ`` + the upper triangle of the
3×3 information; 3D: ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` and ``EDGE_SE3:QUAT``
with the 6×6 information in g2o's order (translation, then rotation). Every relative-pose
factor of the graph is written (odometry, scan matches, loop closures; a robust one with
the information of its Gaussian), at the final estimate; the anchored first keyframe is
``FIX``-ed, as g2o writes a prior.
"""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np

from ..errors import InputError
from ..io.files import atomic_open

# GTSAM's Pose3 tangent order is (rotation, translation); g2o's is (translation, rotation)
_TO_G2O_3D = np.r_[3:6, 0:3]


def _information(factor) -> np.ndarray:
    """The information matrix of a factor's noise model (a robust model's Gaussian)."""
    model = factor.noiseModel()
    if isinstance(model, gtsam.noiseModel.Robust):
        model = model.noise()
    R = model.R()
    return R.T @ R


def _upper(m: np.ndarray) -> str:
    return " ".join(f"{m[i, j]:.9g}" for i in range(len(m)) for j in range(i, len(m)))


def write_g2o(path: str | Path, isam: gtsam.ISAM2) -> dict[str, int]:
    """Write the graph held by ``isam`` at its current estimate; returns the counts of
    vertices, edges and fixed vertices."""
    values = isam.calculateEstimate()
    graph = isam.getFactorsUnsafe()
    keys = sorted(values.keys())
    lines, edges, fixed = [], 0, []
    planar = bool(keys) and isinstance(_value(values, keys[0]), gtsam.Pose2)
    for k in keys:
        p = _value(values, k)
        if planar:
            lines.append(f"VERTEX_SE2 {k} {p.x():.9f} {p.y():.9f} {p.theta():.9f}")
        else:
            t, q = p.translation(), p.rotation().toQuaternion()
            lines.append(f"VERTEX_SE3:QUAT {k} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
                         f"{q.x():.9f} {q.y():.9f} {q.z():.9f} {q.w():.9f}")
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:  # removed (replaced) factors leave an empty slot
            continue
        if isinstance(f, gtsam.PriorFactorPose2 | gtsam.PriorFactorPose3):
            fixed.append(f.keys()[0])
            continue
        if isinstance(f, gtsam.BetweenFactorPose2):
            m, info = f.measured(), _information(f)
            lines.append(f"EDGE_SE2 {f.keys()[0]} {f.keys()[1]} {m.x():.9f} {m.y():.9f} "
                         f"{m.theta():.9f} {_upper(info)}")
        elif isinstance(f, gtsam.BetweenFactorPose3):
            m, info = f.measured(), _information(f)[np.ix_(_TO_G2O_3D, _TO_G2O_3D)]
            t, q = m.translation(), m.rotation().toQuaternion()
            lines.append(f"EDGE_SE3:QUAT {f.keys()[0]} {f.keys()[1]} {t[0]:.9f} {t[1]:.9f} "
                         f"{t[2]:.9f} {q.x():.9f} {q.y():.9f} {q.z():.9f} {q.w():.9f} "
                         f"{_upper(info)}")
        else:
            continue
        edges += 1
    lines += [f"FIX {k}" for k in sorted(set(fixed))]
    with atomic_open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return {"vertices": len(keys), "edges": edges, "fixed": len(set(fixed))}


def _value(values: gtsam.Values, key: int):
    try:
        return values.atPose2(key)
    except RuntimeError:
        return values.atPose3(key)


def read_g2o_2d(path: str | Path) -> tuple[gtsam.NonlinearFactorGraph, np.ndarray]:
    """A planar graph written by ``write_g2o`` (or any g2o file of ``VERTEX_SE2`` /
    ``EDGE_SE2`` with vertices 0 … K−1): its factors (as GTSAM reads them, Gaussian) and
    the vertices' poses ``(K, 3)``. A 3D, damaged or gappy file is an ``InputError``."""
    text = Path(path).read_text(errors="replace")
    if "VERTEX_SE3" in text or "EDGE_SE3" in text:
        raise InputError(f"{path}: a 3D pose graph, not a planar one")
    try:
        graph, values = gtsam.readG2o(str(path), False)
    except RuntimeError as exc:
        raise InputError(f"{path}: damaged pose graph ({exc})") from exc
    keys = sorted(values.keys())
    if not keys or keys != list(range(len(keys))):
        raise InputError(f"{path}: the pose graph's vertices must be 0 … K-1 "
                         f"({len(keys)} vertices)")
    poses = np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(k) for k in keys)])
    for i in range(graph.size()):
        if max(graph.at(i).keys()) >= len(keys):
            raise InputError(f"{path}: an edge names a vertex the graph does not have")
    return graph, poses
