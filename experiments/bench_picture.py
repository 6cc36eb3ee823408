"""Memory of drawing a replay's ``map.png``: extra peak RSS for a picture of N pixels.

    python experiments/bench_picture.py [--pixels 4000000]

Each case runs in a new process: a random probability raster of ``--pixels`` pixels (the
replay's picture limit by default) is made, the process's RSS noted, then the picture
written; printed is the peak RSS above that point (matplotlib and Pillow already loaded;
the peak is restarted through ``/proc/self/clear_refs``, so Linux only). ``save_png``
composes the picture from colour-mapped bytes; the baseline hands matplotlib the float
raster (what ``save_png`` did before), drawn the same way.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from common import save_result

CASE = r"""
import json, sys, tempfile
import numpy as np
from slam_hilbert.viz.render2d import Raster, save_png
side = int(float(sys.argv[2]) ** 0.5)
prob = np.random.default_rng(0).random((side, side))
raster = Raster(prob, np.zeros(2), 0.05)
def status_mib(field):
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith(field)) / 1024
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import PIL.Image
import slam_hilbert.io.files  # what save_png imports on first use
with open("/proc/self/clear_refs", "w") as fh:  # restart the peak (VmHWM) from here
    fh.write("5")
before = status_mib("VmRSS")  # the libraries are loaded: what is left is the picture's
out = tempfile.NamedTemporaryFile(suffix=".png").name
if sys.argv[1] == "floats":
    fig = plt.figure(figsize=((side + 190) / 100, (side + 95) / 100), dpi=100)
    ax = fig.add_axes((75 / (side + 190), 55 / (side + 95), side / (side + 190),
                       side / (side + 95)))
    im = ax.imshow(prob, origin="lower", cmap="RdBu_r", vmin=0, vmax=1,
                   interpolation="nearest", aspect="auto")
    fig.colorbar(im)
    fig.savefig(out, dpi=100)
else:
    save_png(raster, out, "picture")
peak = status_mib("VmHWM")
print(json.dumps({"pixels": side * side, "extra_mib": peak - before}))
"""


def run(case: str, pixels: int) -> dict:
    out = subprocess.run([sys.executable, "-c", CASE, case, str(pixels)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pixels", type=float, default=4e6)
    args = ap.parse_args()
    rows = {case: run(case, int(args.pixels)) for case in ("save_png", "floats")}
    for case, r in rows.items():
        print(f"{case:>9}: {r['pixels']:,} pixels, {r['extra_mib']:.0f} MiB above the raster")
    ratio = rows["floats"]["extra_mib"] / rows["save_png"]["extra_mib"]
    print(f"ratio floats / save_png: {ratio:.1f}")
    save_result("bench_picture", rows)


if __name__ == "__main__":
    main()
