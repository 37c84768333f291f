"""The outflow boundary: marks the particles past the outflow plane x_out inactive."""

import taichi as ti

__all__ = ["OutflowRemover"]


@ti.kernel
def _mark_beyond(pos: ti.template(), active: ti.template(), n: ti.i32, x_cut: ti.f64) -> ti.i32:
    c = 0
    for i in range(n):
        if active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_cut:
            active[i] = 0
            c += 1
    return c


@ti.kernel
def _remove_beyond(pos: ti.template(), active: ti.template(), n: ti.i32, x_cut: ti.f64,
                   x_due: ti.f64) -> ti.i32:
    """If any active particle is beyond x_due, mark every one beyond x_cut inactive (as
    _mark_beyond); returns how many were marked. One launch of two parallel passes: the
    count beyond x_due, then the marking, whose slots skip it unless that count is > 0
    (the marks and their count do not depend on the order of the slots)."""
    due = 0
    for i in range(n):
        if active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_due:
            due += 1
    c = 0
    for i in range(n):
        if due > 0 and active[i] == 1 and ti.cast(pos[i][0], ti.f64) > x_cut:
            active[i] = 0
            c += 1
    return c


class OutflowRemover:
    """Deletes (marks inactive) the particles with x > x_out.

    ``slack`` >= 0 batches deletions: nothing is marked until some particle is beyond
    ``x_out + slack``; then every particle beyond ``x_out`` is. 0 (default) deletes at every
    step. ``check_every`` >= 1: look only on steps that are multiples of it (``apply(state,
    step)``; the others return 0 without a launch, and the step number, not a call count,
    decides, so a resumed run checks on the same steps); with a slack, a particle then gets
    at most ``check_every`` steps of motion past ``x_out + slack`` before it goes. The caller
    compacts the state and invalidates neighbour lists when the count > 0.
    """

    def __init__(self, x_out: float, slack: float = 0.0, check_every: int = 1):
        if slack < 0:
            raise ValueError(f"slack must be >= 0, got {slack}")
        if int(check_every) < 1:
            raise ValueError(f"check_every must be >= 1, got {check_every}")
        self.x_out = float(x_out)
        self.slack = float(slack)
        self.check_every = int(check_every)

    def apply(self, state, step: int | None = None) -> int:
        """Mark the particles past the outflow plane inactive; returns how many. ``step``:
        the step number (checked only when a multiple of ``check_every``; None: always)."""
        if state.n == 0 or (step is not None and step % self.check_every):
            return 0
        if self.slack > 0:  # count beyond x_out + slack and mark beyond x_out: one launch
            return int(_remove_beyond(state.position, state.active, state.n, self.x_out,
                                      self.x_out + self.slack))
        return int(_mark_beyond(state.position, state.active, state.n, self.x_out))
