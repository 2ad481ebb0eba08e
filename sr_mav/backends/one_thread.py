"""Imported first in the pool's fork server: one BLAS/OpenMP thread per worker, as Ray gives its tasks.

A worker per core already fills the machine; numpy's OpenBLAS would start a thread per core in every
worker on top, and on 2 cores that costs a campaign about 15 % of its wall time (80 missions: 7.9-8.3 s
against 9.6-9.7 s, docs/campaign.md). Set before numpy is imported there; a value the user set wins.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
