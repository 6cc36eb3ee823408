"""Stage timing and the names of every stage, counter and skip reason a run reports.

The names are the keys of ``metrics.json`` (``stage_s``, ``slam_counts``, ``skipped``,
``repaired``), snake_case, defined once here so that components, the pipeline, tests and
users agree on them.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

T = TypeVar("T")


class Stage:
    """Disjoint stages of a replay (``metrics.json`` ``stage_s``, seconds)."""

    IO = "io"  # indexing, reading and decoding, outputs
    ODOMETRY_OFFSET = "odometry_offset_estimate"
    TRACKING = "tracking"  # scans between keyframes matched to the local map
    KEYFRAME_MATCHING = "keyframe_matching"
    LOOP_VERIFICATION = "loop_verification"
    GRAPH = "graph"  # factor insertion, iSAM2 updates, marginals for the loop gate
    MAPPING = "mapping"  # online training and the final rebuild
    ADAPTATION = "adaptation"  # re-presenting moved keyframes after a closure
    MAP_WAIT = "map_wait"  # waiting for the map thread (see ``MAP_THREAD``)
    PLACEMENT = "placement"  # the global search placing a log in a prior map
    LOCALIZATION = "localization"  # scans registered to a prior map (--localize)


# With the map trained on its own thread (``[map] background``), these stages run beside
# the others: they are the map thread's busy time, and ``stage_s`` may add up to more than
# the wall time.
MAP_THREAD = (Stage.MAPPING, Stage.ADAPTATION)


class Count:
    """Events of the SLAM components (``metrics.json`` ``slam_counts``)."""

    TRACKED_SCANS = "tracked_scans"
    TRACKING_SEARCHES = "tracking_searches"
    KEYFRAME_SEARCHES = "keyframe_searches"
    SCAN_MATCHES = "scan_matches"
    DEGENERATE_SCAN_MATCHES = "degenerate_scan_matches"
    FAILED_MATCHES = "failed_matches_odometry_only"
    TOO_FEW_POINTS = "too_few_points_to_match"
    LOOP_CANDIDATES = "loop_candidates"
    SEARCHES_SETTLED = "loop_searches_skipped_stretch_closed"  # see settled_spacing
    CLOSURES_INCONSISTENT = "closures_rejected_inconsistent_with_graph"
    CLOSURES_AWAITING_AGREEMENT = "closures_awaiting_agreement"
    CLOSURES_WITHOUT_AGREEMENT = "closures_refused_without_agreement"
    CLOSURES_BY_AGREEMENT = "closures_accepted_by_agreement"
    FAILED_OPTIMISATIONS = "failed_optimisations"
    ODOMETRY_REISSUES = "odometry_reissues"  # the odometry factors re-issued, recalibrated
    ADAPTED_KEYFRAMES = "adapted_keyframes"
    ADAPTATION_INPUTS_AS_POINTS = "adaptation_inputs_wider_than_max_sigma_as_points"
    ADAPTATION_KEYFRAMES_DEFERRED = "adaptation_keyframes_deferred_by_budget"
    PLACEMENT_SEARCHES = "prior_map_placement_searches"
    NOT_PLACED = "scans_dropped_before_the_log_was_placed_in_the_prior_map"
    LOCALIZED_SCANS = "scans_registered_to_the_prior"
    LOCALIZATION_SEARCHES = "localization_searches"  # a correlative search before ICP
    LOCALIZED_BY_ODOMETRY = "scans_carried_by_odometry_match_failed"


class Skip:
    """Why input messages were skipped (``skipped``) or repaired (``repaired``)."""

    UNDECODABLE_SCAN = "undecodable_scan"
    UNDECODABLE_ODOMETRY = "undecodable_odometry_or_tf"
    EMPTY_SCAN = "empty_scan"
    BAD_ANGLE_INCREMENT = "bad_angle_increment"
    BEAM_COUNT_MISMATCH = "beam_count_does_not_match_angles"
    NO_VALID_RANGE = "no_valid_range"
    OUTSIDE_ODOMETRY = "outside_odometry_time_span"
    ODOMETRY_GAP = "inside_odometry_gap"
    OUT_OF_ORDER = "out_of_order_beyond_reorder_window"
    DUPLICATE_ODOMETRY_STAMPS = "duplicate_odometry_stamps"
    DUPLICATE_GROUND_TRUTH_STAMPS = "duplicate_ground_truth_stamps"
    DUPLICATE_SCAN = "duplicate_scan_stamp"
    TOO_MANY_BEAMS = "too_many_beams"  # scans over [input] max_beams, clouds over max_points
    NONFINITE_ODOMETRY = "nonfinite_odometry"
    IMPLAUSIBLE_ODOMETRY = "implausible_odometry_messages"
    ODOMETRY_JUMPS_BRIDGED = "odometry_jumps_bridged"  # a repair
    STOPPED_EARLY = "stopped_early"
    REVERSING_ODOMETRY = "odometry_forward_while_reversing"  # a repair, not a skip
    NONFINITE_POINTS = "nonfinite_cloud_points"  # points of clouds, not whole clouds
    NO_TRANSFORM = "no_transform_to_fixed_frame_at_stamp"
    TRANSFORM_CYCLE = "transform_tree_cycle_through_sensor_frame"
    CLOSE_POINTS = "cloud_points_closer_than_min_range"  # points, not clouds
    THINNED_POINTS = "cloud_points_thinned_to_the_sample_budget"  # points, not clouds
    REPEATED_CLOUD = "cloud_repeating_the_previous_one"  # a driver re-sending stale data


class StageTimer:
    """Accumulates wall time per stage; nested stages are subtracted from the enclosing
    one, so the totals are disjoint and add up to the time spent inside any stage."""

    def __init__(self) -> None:
        self.totals: Counter = Counter()
        self._stack: list[list] = []  # [name, start, time taken by nested stages]
        self._lock = threading.Lock()

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        frame = [name, time.perf_counter(), 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            elapsed = time.perf_counter() - frame[1]
            with self._lock:
                self.totals[name] += elapsed - frame[2]
            if self._stack:
                self._stack[-1][2] += elapsed

    def add(self, name: str, seconds: float) -> None:
        """Charge ``seconds`` measured elsewhere (another thread) to ``name``."""
        with self._lock:
            self.totals[name] += seconds

    def timed(self, name: str, work: Callable[..., T], *args: Any) -> T:
        """``work(*args)`` with its wall time charged to ``name`` by ``add``: for work run
        on another thread, beside the caller's own (nested) stages."""
        t = time.perf_counter()
        try:
            return work(*args)
        finally:
            self.add(name, time.perf_counter() - t)

    def rounded(self, digits: int = 3) -> dict[str, float]:
        with self._lock:
            return {k: round(v, digits) for k, v in self.totals.items()}


def peak_rss_bytes() -> int:
    """The process's peak resident memory so far (bytes; 0 where the platform has no
    ``resource``)."""
    try:
        import resource
    except ImportError:  # Windows
        return 0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)  # macOS: bytes, else KiB

