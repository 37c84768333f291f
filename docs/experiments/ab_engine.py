"""What the session 12 A/B scripts share: one engine, restarted from one state, and its end
state in particle order (slots are re-sorted at every rebuild)."""
import numpy as np


def restart(e, start):
    """Positions and velocities of ``start`` (a ``state.to_numpy()``), forces current."""
    e.state.load_numpy({"position": start["position"], "velocity": start["velocity"]})
    e.invalidate()
    e.compute_forces()


def end_state(e):
    """(positions, velocities) sorted by particle id."""
    st = e.state.to_numpy()
    o = np.argsort(st["pid"])
    return st["position"][o], st["velocity"][o]
