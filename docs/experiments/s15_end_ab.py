"""Session 15: run()'s end (the final forces and half kick) done by the pooled launch's
workers against the host's two launches (the launch's ``finish`` argument forced to 0),
pieces of run() taking turns on one engine (s15_common.pieces_ab). Each mode is listed
twice: the repeat is the A/A control. The results are the same bit for bit
(tests/test_dem.py::test_pooled_passes_equal_plain_passes); only the time differs.

    # particles, threads, steps a piece, pieces a block, blocks:
    python docs/experiments/s15_end_ab.py 10000 2 100 20 16
"""
import sys

from s15_common import pieces_ab, print_ab, warm_engine

N, threads, P, pieces, blocks = (int(a) for a in sys.argv[1:6])
e = warm_engine(N, threads)
kernel = e._fused_steps_pool


def host_end(*a):  # the same launch, run()'s end left to the host
    return kernel(*a[:11], 0, a[12])


modes = {"host": host_end, "pool": kernel, "host (A/A)": host_end, "pool (A/A)": kernel}


def use(k):
    e._fused_steps_pool = k


ns = pieces_ab(e, modes, use, P, pieces, blocks)
print_ab(ns)
