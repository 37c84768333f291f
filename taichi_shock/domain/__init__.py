"""The shock-attached domain: inflow, outflow, ledger, hard-sphere sampling, Voronoi volumes."""
