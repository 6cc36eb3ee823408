"""The slam-hilbert command line.

A run keeps both cores busy with threads of its own (the map thread, the compiled feature
kernels on every core), while its matrix products are small (a scan's 6 × 6 normal
equations): OpenBLAS's own threads then only spin on the cores the run needs, so BLAS is
held to one thread unless the environment says otherwise (set before numpy is loaded).
"""

import os

for _variable in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
