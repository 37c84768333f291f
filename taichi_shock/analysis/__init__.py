"""Statistics of saved runs (paper section III-IV): pure NumPy/SciPy, no Taichi.

Arrays in, NumPy out; nothing here holds simulation state, so a run file someone sent you can
be analysed without a GPU or Taichi.

* :mod:`.averages`      slabs, plane and ensemble averages, volume fraction by counting,
                        Voronoi volume-fraction mean and variance (eqs 25-30)
* :mod:`.temperature`   granular temperature about a smooth streamwise mean (eqs 31-32)
* :mod:`.three_gamma`   the 3Gamma Voronoi free-volume distribution (eqs 34-39), the fitted
                        delta(phi), m(phi) table, the travelling-wave average (eq 38)
* :mod:`.hard_spheres`  equilibrium hard-sphere fluids (Monte Carlo) behind that table
* :mod:`.run_analysis`  ``taichi-shock analyze RUN_DIR``
"""
