"""Start-up benchmark: what a run spends compiling, the first time and the second.

    python experiments/bench_startup.py

Runs ``slam-hilbert demo`` twice, each in a new process sharing one empty numba cache
folder: the first compiles every kernel it uses and writes them to the cache, the second
should load them all. Each reports its wall time, the seconds numba spent compiling
(``numba:compile`` events) and how many kernels it compiled; then ``slam-hilbert --help``
in a new process (no heavy import).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

from common import save_result

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from numba.core import event
from slam_hilbert.cli.main import main
compiled, open_ = [], []
class Compiles(event.Listener):
    def on_start(self, ev):  # compilations nest (a kernel compiles the kernels it calls)
        open_.append(len(compiled))
        compiled.append([ev.data["dispatcher"].py_func.__qualname__, time.perf_counter()])
    def on_end(self, ev):
        compiled[open_.pop()].append(time.perf_counter())
listener = Compiles()
event.register("numba:compile", listener)
status = main(["demo", "--out", sys.argv[1], "--overwrite"])
wall = time.perf_counter() - t0
# nested compilations (a kernel calling another) overlap: count only outermost spans
spans, total, end = sorted((s, e) for _, s, e in compiled), 0.0, 0.0
for s, e in spans:
    if s >= end:
        total += e - s
        end = e
    elif e > end:
        total += e - end
        end = e
print(json.dumps({"status": status, "wall_s": wall, "compile_s": total,
                  "kernels": sorted({name for name, *_ in compiled})}))
"""


def run_demo(out: str, env: dict) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, out], env=env, capture_output=True,
                          text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(tmp, "numba")}
        first = run_demo(os.path.join(tmp, "demo1"), env)
        second = run_demo(os.path.join(tmp, "demo2"), env)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "slam_hilbert", "--help"], check=True,
                   capture_output=True)
    t_help = time.perf_counter() - t
    for name, r in (("first run (empty cache)", first), ("second run", second)):
        print(f"{name}: demo {r['wall_s']:.1f} s, compiling {r['compile_s']:.2f} s "
              f"({len(r['kernels'])} kernels)")
    print(f"second run compiled: {', '.join(second['kernels']) or 'nothing'} "
          f"(target < 1 s compiling)")
    print(f"slam-hilbert --help: {t_help:.2f} s")
    save_result("bench_startup", {"first": first, "second": second, "help_s": t_help})


if __name__ == "__main__":
    main()
