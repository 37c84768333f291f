"""Warm-up until statistically stationary, then sampling.

The run starts from a uniform bed at phi0 moving at u0, so the downstream region first has to
compact and relax. Statistics are sampled only once the run is stationary by this criterion:

- at least the scene's ``numerics.warmup_flow_throughs`` have passed (``min_steps``), and
- the number of active particles, averaged over each of the last two windows of a quarter of
  a flow-through time, differs between the two windows by less than ``tolerance`` (2 %) of
  their mean — the particle content of the domain no longer drifts.

If that has not happened by ``max_steps`` (3 x the planned warm-up, and never beyond half the
run), sampling starts anyway and the run summary says ``"stationary": false``. The count is
the ledger's active count, checked against the device every step, so the monitor costs
nothing. Its state travels in checkpoints so a resumed run decides exactly as an
uninterrupted one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class StationarityMonitor:
    min_steps: int
    window_steps: int
    max_steps: int
    tolerance: float = 0.02
    every: int = 1
    counts: list[int] = field(default_factory=list)
    sampling_from: int | None = None
    stationary: bool | None = None
    relative_change: float | None = None

    @classmethod
    def for_run(cls, warm_steps: int, steps_per_flow_through: int, total_steps: int,
                tolerance: float = 0.02) -> StationarityMonitor:
        window = max(1, steps_per_flow_through // 4)
        every = max(1, window // 25)
        mon = cls(min_steps=warm_steps, window_steps=window,
                  max_steps=max(warm_steps, min(3 * warm_steps, total_steps // 2)),
                  tolerance=tolerance, every=every)
        if warm_steps == 0:  # no warm-up asked for: sample from the start, nothing checked
            mon.sampling_from = 0
        return mon

    def record(self, step: int, active: int) -> None:
        """Call after every step; decides once when sampling may begin."""
        if self.sampling_from is not None:
            return
        recorded = step % self.every == 0
        if recorded:
            self.counts.append(int(active))
        n = self.window_steps // self.every
        capped = step >= self.max_steps  # checked every step: the cap never waits for a record
        # the windows are tested at every record, and once more at the cap (so a run whose
        # cap is its warm-up, max_steps == min_steps, is still tested and reports the change)
        if (recorded or capped) and step >= self.min_steps and n > 0 \
                and len(self.counts) >= 2 * n:
            a = sum(self.counts[-2 * n:-n]) / n
            b = sum(self.counts[-n:]) / n
            self.relative_change = abs(b - a) / max(0.5 * (a + b), 1e-300)
            if self.relative_change < self.tolerance:
                self.sampling_from, self.stationary = step, True
                return
        if capped:
            self.sampling_from, self.stationary = step, False

    def sampling(self, step: int) -> bool:
        return self.sampling_from is not None and step >= self.sampling_from

    def state_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_state_dict(cls, d: dict) -> StationarityMonitor:
        return cls(**d)

    def summary(self) -> dict:
        return {"warmup_steps": self.sampling_from, "stationary": self.stationary,
                "stationarity_relative_change": self.relative_change,
                "stationarity_tolerance": self.tolerance,
                "stationarity_window_steps": self.window_steps}
