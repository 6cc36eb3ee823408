"""Map-quality metrics: ROC AUC and negative log-likelihood."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..validation import as_labels


def roc_auc(y_true: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann–Whitney U), ties counted half; O(N log N)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = as_labels(np.asarray(y_true).ravel(), len(s))
    if not np.isfinite(s).all():
        raise InputError("scores contain NaN or inf")
    n_pos = float(y.sum())
    n_neg = float(len(y) - n_pos)
    if n_pos == 0 or n_neg == 0:
        raise InputError("roc_auc needs both occupied (1) and free (0) samples")
    ranks = average_ranks(s)
    return float((ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks of ``values`` ``(N,)``, tied values sharing the mean of their ranks
    (``scipy.stats.rankdata``'s default, without its 0.35 s import)."""
    order = np.argsort(values, kind="mergesort")
    ordered = values[order]
    new_group = np.r_[True, ordered[1:] != ordered[:-1]]
    starts = np.flatnonzero(new_group)
    ends = np.r_[starts[1:], len(values)]
    ranks = np.empty(len(values))
    ranks[order] = ((starts + ends + 1) / 2.0)[np.cumsum(new_group) - 1]
    return ranks


def mean_nll(y_true: np.ndarray, prob: np.ndarray, eps: float = 1e-12) -> float:
    """Mean negative log-likelihood of {0,1} labels under occupancy probabilities."""
    p = np.clip(np.asarray(prob, dtype=np.float64), eps, 1 - eps)
    y = as_labels(np.asarray(y_true).ravel(), len(p))
    return float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean())


def relations_error(times: np.ndarray, poses: np.ndarray, relations: np.ndarray,
                    max_stamp_gap: float = 0.5) -> dict:
    """Kümmerle et al. (2009) relations metric of a trajectory.

    ``relations`` ``(K, 5)``: t1, t2, and the true pose of t2 in t1's frame. Poses at the
    stamps are interpolated (SE(2)); relations whose stamps lie outside the trajectory or
    farther than ``max_stamp_gap`` s from any trajectory stamp are left out and counted.
    Returns mean/std of translational (m) and rotational (deg) error and the count.
    """
    from ..geometry.se2 import between, interpolate_poses

    t = np.asarray(times, dtype=np.float64)
    rel = np.asarray(relations, dtype=np.float64)
    if len(t) < 2:
        raise InputError("the trajectory needs at least two poses")

    def near(ts):
        i = np.clip(np.searchsorted(t, ts), 1, len(t) - 1)
        gap = np.minimum(np.abs(t[i] - ts), np.abs(t[i - 1] - ts))
        return (ts >= t[0]) & (ts <= t[-1]) & (gap <= max_stamp_gap)

    ok = near(rel[:, 0]) & near(rel[:, 1])
    if not ok.any():
        raise InputError("no relation falls inside the trajectory's time span")
    r = rel[ok]
    p1 = interpolate_poses(r[:, 0], t, poses)
    p2 = interpolate_poses(r[:, 1], t, poses)
    err = between(r[:, 2:5], between(p1, p2))
    trans = np.hypot(err[:, 0], err[:, 1])
    rot = np.degrees(np.abs(err[:, 2]))
    return {"trans_mean_m": float(trans.mean()), "trans_std_m": float(trans.std()),
            "rot_mean_deg": float(rot.mean()), "rot_std_deg": float(rot.std()),
            "trans_sq_mean_m2": float((trans**2).mean()),
            "rot_sq_mean_deg2": float((rot**2).mean()),
            "count": int(ok.sum()), "left_out": int((~ok).sum())}


def odometry_offset_errors(relations: np.ndarray, odom_times: np.ndarray,
                           odom_poses: np.ndarray, offsets: np.ndarray,
                           max_span: float = 3.0) -> np.ndarray:
    """Mean rotational error (deg) of odometry alone on the relations shorter than
    ``max_span`` s, with odometry looked up at the relation stamps + each offset (s).

    Over short spans odometry drift is small, so a laser/odometry clock offset dominates
    the error in turns: the minimum over ``offsets`` is the offset the relations support.
    """
    from ..geometry.se2 import between, interpolate_poses

    rel = np.asarray(relations, dtype=np.float64)
    ot = np.asarray(odom_times, dtype=np.float64)
    r = rel[(rel[:, 1] - rel[:, 0] < max_span) & (rel[:, 0] > ot[0] + 1)
            & (rel[:, 1] < ot[-1] - 1)]
    if not len(r):
        raise InputError(f"no relation shorter than {max_span} s inside the odometry track")
    out = []
    for off in np.asarray(offsets, dtype=np.float64):
        e = between(r[:, 2:5], between(interpolate_poses(r[:, 0] + off, ot, odom_poses),
                                       interpolate_poses(r[:, 1] + off, ot, odom_poses)))
        out.append(float(np.degrees(np.abs(e[:, 2])).mean()))
    return np.asarray(out)


def rigid_alignment(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the rotation and translation that best carry the positions ``est``
    ``(N, D)`` onto ``ref`` in least squares (Umeyama without scale; D = 2 or 3)."""
    est, ref = np.asarray(est, float), np.asarray(ref, float)
    me, mr = est.mean(0), ref.mean(0)
    u, _, vt = np.linalg.svd((est - me).T @ (ref - mr))
    d = np.ones(est.shape[1])
    d[-1] = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag(d) @ u.T
    return rot, mr - rot @ me


def aligned_position_rms(est: np.ndarray, ref: np.ndarray) -> float:
    """RMS distance (m) between positions ``est`` and ``ref`` ``(N, D)`` after the best
    rigid alignment of ``est`` onto ``ref``: what ``evo_ape --align`` reports."""
    if len(est) == 0:
        return float("nan")
    rot, t = rigid_alignment(est, ref)
    res = np.asarray(est, float) @ rot.T + t - np.asarray(ref, float)
    return float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
