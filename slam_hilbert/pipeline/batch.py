"""Many logs, one replay each, as independent jobs on Dask distributed: a local cluster
sized to the machine by default, or an existing cluster (``dask scheduler`` / ``dask
worker``) at a scheduler address. One failed log is reported in its row and does not
stop the others."""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..config import RunConfig, config_from_dict
from ..errors import InputError, SlamHilbertError

log = logging.getLogger(__name__)

COLUMNS = ("log", "status", "scans", "keyframes", "loop_closures", "relations_m", "ate_rms_m",
           "auc", "truncated", "wall_time_s", "reason")
PROGRESS_TOPIC = "slam_hilbert.progress"  # workers' progress events (Dask's log_event)
PROGRESS_EVERY = 10.0  # seconds between a log's progress events
SCHEDULER_TIMEOUT = 10.0  # seconds a scheduler has to answer


class BatchInterrupted(SlamHilbertError):
    """Ctrl-C / SIGTERM stopped a batch; ``rows`` (finished logs, the rest interrupted)
    are in the summary written first."""

    def __init__(self, rows: list[dict]) -> None:
        done = sum(r.get("status") not in ("interrupted", None) for r in rows)
        super().__init__(f"batch interrupted after {done} of {len(rows)} logs")
        self.rows = rows


def _progress_events(name: str, every: float) -> Callable[[int, int | None], None] | None:
    """A replay progress callback that sends an event to the client every ``every`` s,
    when running on a Dask worker."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None
    last = [time.perf_counter()]

    def send(i: int, n: int | None) -> None:
        now = time.perf_counter()
        if now - last[0] >= every:
            last[0] = now
            worker.log_event(PROGRESS_TOPIC, {"log": name, "scans": i, "total": n})

    return send


def replay_job(log_path: str, out_dir: str, cfg: dict[str, Any], overwrite: bool,
               progress_every: float = PROGRESS_EVERY) -> dict:
    """One log's replay on a worker: its summary row, ``status`` ok or failed (with the
    one-line reason); relations are scored when ``<log>.relations`` lies beside it."""
    from ..evaluation.protocols import evaluate_run
    from .replay import ReplayInterrupted
    from .run import run_replay

    row: dict[str, Any] = {"log": log_path}
    t = time.perf_counter()
    try:
        m = run_replay(log_path, out_dir, config_from_dict(cfg),
                       _progress_events(Path(out_dir).name, progress_every),
                       overwrite=overwrite)
        row.update({k: m.get(k) for k in ("scans", "keyframes", "loop_closures", "ate_rms_m",
                                          "auc")})
        relations = Path(log_path).with_suffix(".relations")
        if relations.is_file():
            row["relations_m"] = evaluate_run(out_dir, relations)["trans_mean_m"]
        row["status"] = "ok"
        if m.get("log_truncated"):
            row.update(status="partial", truncated="yes",
                       reason=f"the log ends early (truncated or damaged) after "
                              f"{m.get('scans')} scans; mapped up to there")
    except ReplayInterrupted as exc:
        row.update(status="interrupted", reason=str(exc), scans=exc.metrics.get("scans"))
    except (SlamHilbertError, OSError) as exc:
        row.update(status="failed", reason=" ".join(str(exc).split()))
    except Exception as exc:  # a bug on one log must not stop the others
        row.update(status="failed", reason=f"{type(exc).__name__}: {exc}")
    row["wall_time_s"] = round(time.perf_counter() - t, 2)
    return row


def run_names(logs: Sequence[str | Path]) -> list[str]:
    """A run-folder name per log: its file (or bag folder) name without suffix, numbered
    when two logs share one."""
    names: list[str] = []
    for p in logs:
        path = Path(p).resolve()  # "." and "../x/" name their folder, never ""
        base = (path.name if path.is_dir() else path.stem) or "log"
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def max_local_workers() -> int:
    """The most worker processes a local cluster may start: 4 per core (each replay
    holds its log's keyframes and map, ~0.5-1 GiB)."""
    return 4 * (os.cpu_count() or 1)


def address_problem(address: str) -> str | None:
    """Why ``address`` cannot name a Dask scheduler (scheme, host, port), or None."""
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.comm.registry import backends

    try:
        scheme, location = parse_address(address)
        _host, port = parse_host_port(location)
    except ValueError as exc:
        return str(exc)
    if scheme not in backends:
        return f"unknown scheme {scheme!r} (known: {', '.join(sorted(backends))})"
    if not 0 < port < 65536:
        return f"port {port} is out of range"
    return None


def check_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT) -> dict:
    """Ask ``address`` who it is, within ``timeout`` s: the scheduler's identity, or an
    ``InputError`` saying what answered instead (nothing, a server that is not Dask's, a
    Dask process that is not a scheduler, an address that is not one)."""
    import asyncio

    from distributed.core import rpc

    problem = address_problem(address)
    if problem:
        raise InputError(f"--scheduler {address}: not a scheduler address ({problem}); "
                         "expected tcp://host:port")

    async def ask() -> dict:
        r = rpc(address, timeout=timeout)
        try:
            return await r.identity()
        finally:
            await r.close_rpc()

    try:
        ident = asyncio.run(asyncio.wait_for(ask(), timeout))
    except (TimeoutError, OSError) as exc:
        raise InputError(f"--scheduler {address}: no Dask scheduler answered within "
                         f"{timeout:g} s ({type(exc).__name__}: {exc or 'no reply'})"
                         ) from None
    except Exception as exc:  # garbage from another kind of server: any type, MemoryError
        raise InputError(f"--scheduler {address}: the server there is not a Dask "
                         f"scheduler ({type(exc).__name__})") from None
    if not isinstance(ident, dict) or ident.get("type") != "Scheduler":
        kind = ident.get("type") if isinstance(ident, dict) else type(ident).__name__
        raise InputError(f"--scheduler {address}: a Dask {kind}, not a scheduler")
    return ident


def _client(scheduler: str | None, workers: int | None,
            notify: Callable[[str], None] | None = None):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("batch needs Dask distributed: pip install 'slam_hilbert[batch]'"
                         ) from None
    if not log.isEnabledFor(logging.INFO):  # Dask's own chatter only with -v
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler:
        check_scheduler(scheduler)
        client, cluster = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT:g}s"), None
        where = f"scheduler {scheduler}"
    else:
        most = max_local_workers()
        if workers is not None and (not isinstance(workers, int) or not 1 <= workers <= most):
            raise InputError(f"--workers must be a whole number from 1 to {most} (4 per "
                             f"core of this machine), not {workers}")
        n = workers or os.cpu_count() or 1
        quiet = logging.WARNING if log.isEnabledFor(logging.INFO) else logging.CRITICAL
        try:
            # ":0": a free port of the OS's choosing (None still tries 8787 and warns
            # when another cluster holds it)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=quiet)
        except Exception as exc:  # worker processes that cannot start (any type)
            raise InputError(f"could not start a local Dask cluster of {n} workers "
                             f"({type(exc).__name__}: {exc})") from None
        client, where = Client(cluster), "a local cluster"
    if notify:
        n_workers = len(client.scheduler_info().get("workers", {}))
        link = client.dashboard_link if scheduler else None
        notify(f"batch on {where}: {n_workers} worker{'s' * (n_workers != 1)}"
               + (f", dashboard {link}" if link else ""))
    return client, cluster


def _mark_interrupted(run_dir: Path) -> None:
    """A log cut off with its worker: its manifest says interrupted, not running."""
    from .run_folder import MANIFEST, write_manifest

    try:
        status = json.loads((run_dir / MANIFEST).read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        return
    if status == "running":
        write_manifest(run_dir, "interrupted", {"error": "the batch was interrupted"})


def run_batch(logs: Sequence[str | Path], out: str | Path, cfg: RunConfig,
              scheduler: str | None = None, workers: int | None = None,
              overwrite: bool = False, progress: Callable[[dict], None] | None = None,
              notify: Callable[[str], None] | None = None,
              progress_every: float = PROGRESS_EVERY) -> list[dict]:
    """Replay every log into ``out/<name>/``; writes ``summary.csv`` and ``summary.md``
    (one row per log, in the order given) and returns the rows. ``notify`` gets the
    cluster's description and each log's progress lines. Ctrl-C cancels the jobs, marks
    the unfinished logs interrupted, writes the summary, then raises
    ``BatchInterrupted``."""
    from distributed import as_completed

    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = run_names(logs)
    client, cluster = _client(scheduler, workers, notify)
    rows: list[dict | None] = [None] * len(logs)
    interrupted = False
    try:
        if notify:
            client.subscribe_topic(PROGRESS_TOPIC, lambda ev: notify(_progress_line(ev[1])))
        futures = {client.submit(replay_job, str(Path(p).resolve()), str(out / name),
                                 cfg.to_dict(), overwrite, progress_every, pure=False): i
                   for i, (p, name) in enumerate(zip(logs, names, strict=True))}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                rows[i] = fut.result()
            except Exception as exc:  # the worker itself died
                rows[i] = {"log": str(logs[i]), "status": "failed",
                           "reason": f"worker lost: {type(exc).__name__}: {exc}"}
            if progress:
                progress(rows[i])
    except KeyboardInterrupt:
        interrupted = True
        logging.getLogger("distributed").setLevel(logging.CRITICAL)  # cancellation noise
        if cluster is None:  # a shared cluster: free its workers (a local one just stops)
            try:
                client.cancel(list(futures))
            except Exception:  # the scheduler went away as well: nothing more to cancel
                pass
    finally:
        try:
            client.close()
            if cluster is not None:
                cluster.close()
        except Exception as exc:  # the summary matters more than a clean shutdown
            log.debug("closing the cluster: %s", exc)
    final = []
    for i, row in enumerate(rows):
        if row is None:
            _mark_interrupted(out / names[i])
            row = {"log": str(logs[i]), "status": "interrupted",
                   "reason": "the batch was interrupted before this log finished"}
        final.append(row)
    write_summary(out, final)
    if interrupted:
        raise BatchInterrupted(final)
    return final


def _progress_line(event: Any) -> str:
    if not isinstance(event, dict):
        return str(event)
    total = event.get("total")
    of = f" of {total:,}" if total else ""
    return f"  {event.get('log')}: {event.get('scans', 0):,}{of} scans"


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_summary(out: Path, rows: list[dict]) -> None:
    """``summary.csv`` and ``summary.md`` (an aligned Markdown table)."""
    from ..io.files import atomic_open, write_text_atomic

    with atomic_open(out / "summary.csv", "w") as fh:
        w = csv.DictWriter(fh, COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in COLUMNS})
    write_text_atomic(out / "summary.md", markdown_table(rows) + "\n")


def markdown_table(rows: list[dict], columns: Sequence[str] = COLUMNS) -> str:
    cells = [[_fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(columns)]
    line = "| " + " | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)) + " |"
    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |"
            for row in cells]
    return "\n".join([line, rule, *body])
