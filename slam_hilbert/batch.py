"""Many logs, one replay each, as independent jobs on Dask distributed: a local cluster
sized to the machine by default, or an existing cluster (``dask scheduler`` / ``dask
worker``) at a scheduler address. One failed log is reported in its row and does not
stop the others."""

from __future__ import annotations

import csv
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .config import RunConfig, config_from_dict
from .errors import InputError, SlamHilbertError

log = logging.getLogger(__name__)

COLUMNS = ("log", "status", "scans", "keyframes", "loop_closures", "relations_m", "ate_rms_m",
           "auc", "wall_time_s", "reason")


def replay_job(log_path: str, out_dir: str, cfg: dict[str, Any], overwrite: bool) -> dict:
    """One log's replay on a worker: its summary row, ``status`` ok or failed (with the
    one-line reason); relations are scored when ``<log>.relations`` lies beside it."""
    from .evaluation import evaluate_run
    from .pipeline import ReplayInterrupted, run_replay

    row: dict[str, Any] = {"log": log_path}
    t = time.perf_counter()
    try:
        m = run_replay(log_path, out_dir, config_from_dict(cfg), overwrite=overwrite)
        row.update({k: m.get(k) for k in ("scans", "keyframes", "loop_closures", "ate_rms_m",
                                          "auc")})
        relations = Path(log_path).with_suffix(".relations")
        if relations.is_file():
            row["relations_m"] = evaluate_run(out_dir, relations)["trans_mean_m"]
        row["status"] = "ok"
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
        base = Path(p).name if Path(p).is_dir() else Path(p).stem
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def _client(scheduler: str | None, workers: int | None):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("batch needs Dask distributed: pip install 'slam_hilbert[batch]'"
                         ) from None
    if not log.isEnabledFor(logging.INFO):  # Dask's own chatter only with -v
        for name in ("distributed", "dask"):
            logging.getLogger(name).setLevel(logging.WARNING)
    if scheduler:
        return Client(scheduler, timeout="20s"), None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    return Client(cluster), cluster


def run_batch(logs: Sequence[str | Path], out: str | Path, cfg: RunConfig,
              scheduler: str | None = None, workers: int | None = None,
              overwrite: bool = False, progress: Callable[[dict], None] | None = None
              ) -> list[dict]:
    """Replay every log into ``out/<name>/``; writes ``summary.csv`` and ``summary.md``
    (one row per log, in the order given) and returns the rows."""
    from distributed import as_completed

    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = run_names(logs)
    client, cluster = _client(scheduler, workers)
    try:
        futures = {client.submit(replay_job, str(Path(p).resolve()), str(out / name),
                                 cfg.to_dict(), overwrite, pure=False): i
                   for i, (p, name) in enumerate(zip(logs, names, strict=True))}
        rows: list[dict | None] = [None] * len(futures)
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                rows[i] = fut.result()
            except Exception as exc:  # the worker itself died
                rows[i] = {"log": str(logs[i]), "status": "failed",
                           "reason": f"worker lost: {type(exc).__name__}: {exc}"}
            if progress:
                progress(rows[i])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    write_summary(out, [r for r in rows if r is not None])
    return rows


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_summary(out: Path, rows: list[dict]) -> None:
    """``summary.csv`` and ``summary.md`` (an aligned Markdown table)."""
    from .io.files import atomic_open, write_text_atomic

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
