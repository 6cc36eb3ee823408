"""Reading a previous run folder as the prior of a replay (``replay --prior RUN_DIR``):
every check is made before anything is written, and a prior that cannot serve gives one
line naming the file and what is wrong with it."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

from ..config import RunConfig, config_from_dict
from ..errors import InputError, SlamHilbertError
from ..io.session_file import read_session
from ..maps.hilbert_map import HilbertMap, load_map
from ..slam.graph_file import read_g2o_2d
from ..slam.prior import PriorSession
from .run_folder import MANIFEST

log = logging.getLogger(__name__)

SESSION_FILE = "keyframes.npz"
GRAPH_FILE = "graph.g2o"


@dataclass
class PriorRun:
    """A prior run folder read whole: its session (keyframes, graph, track) and map."""

    folder: Path
    session: PriorSession
    hmap: HilbertMap


def load_prior(folder: str | Path, out: str | Path) -> PriorRun:
    """The 2D run in ``folder`` as a prior for a replay into ``out`` (which must be
    another folder: the prior's files stay untouched)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: --prior names no run folder")
    if Path(out).resolve() == folder.resolve():
        raise InputError(f"{folder}: --out must be another folder than --prior (the prior "
                         "stays as it is)")
    try:
        status = json.loads((folder / MANIFEST).read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        status = None
    if status != "complete":
        raise InputError(f"{folder}: not a finished run (manifest status {status!r})")
    if not (folder / "map.npz").exists():
        raise InputError(f"{folder}: no map.npz; a prior needs it")
    try:
        hmap = load_map(folder / "map.npz")
    except SlamHilbertError as exc:
        raise InputError(f"{folder / 'map.npz'}: {exc}") from exc
    if hmap.features.dim_ != 2:
        raise InputError(f"{folder / 'map.npz'}: a {hmap.features.dim_}D map; a 2D log "
                         "needs a 2D prior")
    for name, why in ((GRAPH_FILE, "runs with --poses given or --localize keep none"),
                      (SESSION_FILE, "a run written before sessions were kept")):
        if not (folder / name).exists():
            raise InputError(f"{folder}: no {name}; a prior needs it ({why})")
    session = read_session(folder / SESSION_FILE)
    factors, poses = read_g2o_2d(folder / GRAPH_FILE)
    if len(poses) != len(session.records):
        raise InputError(f"{folder}: {GRAPH_FILE} has {len(poses)} keyframes, "
                         f"{SESSION_FILE} {len(session.records)}")
    return PriorRun(folder, PriorSession(session, poses, factors), hmap)


def with_prior_map_settings(cfg: RunConfig, prior: PriorRun) -> RunConfig:
    """``cfg`` with the ``[features]`` and ``[map]`` the prior's map was made with: a run
    from a prior goes on with that map, so its ``config.toml`` says so (a different
    choice in ``cfg`` is logged and replaced)."""
    made_with = prior.hmap.map_metadata_.get("config") or {}
    if not all(isinstance(made_with.get(k), dict) for k in ("features", "map")):
        return cfg
    ours = cfg.to_dict()
    for section in ("features", "map"):
        if ours[section] != made_with[section]:
            log.warning("%s: [%s] as the prior's map was made, not as configured",
                        prior.folder, section)
    return config_from_dict({**ours, "features": made_with["features"],
                             "map": made_with["map"]}, where=str(prior.folder / "map.npz"))
