"""The `nncert` command line: a thin layer over the library (one module per command)."""

import os as _os

# One BLAS thread unless the user says otherwise. nncert's matrices are small (n, p, width up to
# a few hundred): a second OpenBLAS thread only adds synchronisation, and on a shared machine it
# oversubscribes the cores (measured at n = 100: 5.6 s with one thread, 16 s with two while
# another process runs). The variables are read when numpy loads its BLAS, so this runs before
# any command module imports numpy; a value already in the environment is kept
# (OPENBLAS_NUM_THREADS=4 nncert ... uses four). docs/performance.md, "Threads".
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")
