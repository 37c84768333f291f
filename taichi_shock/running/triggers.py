"""Triggers decide on which steps an observer runs (HOOMD style: ``Periodic(100)``)."""

from __future__ import annotations

from dataclasses import dataclass


class Trigger:
    def __call__(self, step: int) -> bool:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class Periodic(Trigger):
    """Fires when ``step % period == phase`` and ``step >= start``; period 0 never fires."""

    period: int
    phase: int = 0
    start: int = 0

    def __call__(self, step: int) -> bool:
        return self.period > 0 and step >= self.start and step % self.period == self.phase


@dataclass(frozen=True)
class At(Trigger):
    """Fires once, at ``step``."""

    step: int

    def __call__(self, step: int) -> bool:
        return step == self.step


@dataclass(frozen=True)
class Never(Trigger):
    def __call__(self, step: int) -> bool:
        return False


@dataclass(frozen=True)
class Any(Trigger):
    """Fires when any of its triggers fires."""

    triggers: tuple[Trigger, ...]

    def __call__(self, step: int) -> bool:
        return any(t(step) for t in self.triggers)
