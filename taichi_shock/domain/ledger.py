"""The particle ledger: inserted - deleted checked against the active particles every step."""

__all__ = ["ParticleLedger", "LedgerError"]


class LedgerError(RuntimeError):
    """inserted - deleted differs from the active particles: particles were lost or made."""


class ParticleLedger:
    """inserted, deleted and active particles, counted every step, checked against the state."""

    def __init__(self):
        self.inserted = 0
        self.deleted = 0
        self.active = 0  # last checked
        self.steps = 0  # record() calls
        self.checks = 0

    @property
    def expected_active(self) -> int:
        return self.inserted - self.deleted

    def record_inserted(self, k: int) -> None:
        if k < 0:
            raise ValueError(f"cannot insert {k} particles")
        self.inserted += int(k)

    def record_deleted(self, k: int) -> None:
        if k < 0:
            raise ValueError(f"cannot delete {k} particles")
        self.deleted += int(k)

    def record(self, inserted: int = 0, deleted: int = 0) -> None:
        """One step's insertions and deletions."""
        self.record_inserted(inserted)
        self.record_deleted(deleted)
        self.steps += 1

    def check(self, state, active: int | None = None) -> int:
        """Assert inserted - deleted == state.n_active (the kernel count, not ``state.n``);
        returns the active count or raises :class:`LedgerError`.

        ``active``: that count when a kernel that ran anyway this step already made it from
        the ``active`` flags of ``[0, state.n)`` after every slot change of the step (the
        simulation passes what ``GasForces.apply`` returns); None counts with
        ``state.n_active`` (one more launch)."""
        active = int(state.n_active if active is None else active)
        if active != self.expected_active:
            raise LedgerError(
                f"particle ledger broken after {self.steps} steps: inserted {self.inserted} - "
                f"deleted {self.deleted} = {self.expected_active}, but the state holds "
                f"{active} active particles ({active - self.expected_active:+d})")
        self.active = active
        self.checks += 1
        return active

    def as_dict(self) -> dict:
        return {"inserted": self.inserted, "deleted": self.deleted, "active": self.active,
                "steps": self.steps, "checks": self.checks}

    def load_dict(self, d: dict) -> None:
        self.inserted = int(d["inserted"])
        self.deleted = int(d["deleted"])
        self.active = int(d.get("active", self.inserted - self.deleted))
        self.steps = int(d.get("steps", 0))
        self.checks = int(d.get("checks", 0))
