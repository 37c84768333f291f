"""Session 15: run() with the plain list rebuild (~20 parallel tasks) against the pooled one
(VerletList.POOLED_REBUILD: three), pieces of run() taking turns on one engine
(s15_common.pieces_ab). Each mode is listed twice: the repeat is the A/A control. The
results are the same bit for bit
(tests/test_neighbors.py::test_pooled_rebuild_equals_plain_kernels); only the time differs.

    # particles, threads, steps a piece, pieces a block, blocks:
    python docs/experiments/s15_run_ab.py 10000 2 100 20 16
"""
import sys

from s15_common import pieces_ab, warm_engine

N, threads, P, pieces, blocks = (int(a) for a in sys.argv[1:6])
e = warm_engine(N, threads)
nl = e.nlist
pooled = nl._pool_workers()
modes = {"plain": 0, "pooled": pooled, "plain (A/A)": 0, "pooled (A/A)": pooled}


def use(w):
    nl._pool_workers = lambda: w


ns = pieces_ab(e, modes, use, P, pieces, blocks)
print(f"pooled / plain: {ns['pooled'] / ns['plain']:.3f} and "
      f"{ns['pooled (A/A)'] / ns['plain (A/A)']:.3f} (A/A: plain "
      f"{ns['plain (A/A)'] / ns['plain']:.3f}, pooled {ns['pooled (A/A)'] / ns['pooled']:.3f})")
