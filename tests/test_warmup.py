"""The warm-up criterion: sampling starts once the particle count stops drifting."""

from taichi_shock.running.warmup import StationarityMonitor


def test_waits_for_a_plateau_then_samples():
    mon = StationarityMonitor.for_run(warm_steps=600, steps_per_flow_through=400,
                                      total_steps=4000)
    for step in range(1, 4001):
        count = 1000 + min(step, 1500)  # grows until step 1500, then flat
        mon.record(step, count)
        if mon.sampling_from is not None:
            break
    assert mon.stationary is True
    assert 1500 < mon.sampling_from <= 1500 + 2 * mon.window_steps
    assert mon.sampling(mon.sampling_from) and not mon.sampling(mon.sampling_from - 1)


def test_gives_up_at_max_steps_and_says_so():
    mon = StationarityMonitor.for_run(warm_steps=100, steps_per_flow_through=100,
                                      total_steps=10000)
    for step in range(1, 1000):
        mon.record(step, 100 + 10 * step)  # never stationary
    assert mon.sampling_from == mon.max_steps == 300 and mon.stationary is False


def test_no_warmup_samples_from_start_and_state_round_trips():
    mon = StationarityMonitor.for_run(0, 100, 1000)
    assert mon.sampling(0) and mon.stationary is None
    again = StationarityMonitor.from_state_dict(mon.state_dict())
    assert again == mon


def test_cap_reached_between_records_still_starts_sampling():
    # a short run: the recording stride (window / 25) is longer than the warm-up cap
    mon = StationarityMonitor.for_run(warm_steps=299, steps_per_flow_through=14153,
                                      total_steps=300)
    assert mon.every > 1 and mon.max_steps % mon.every
    for step in range(1, 301):
        mon.record(step, 1000)
    assert mon.sampling_from == mon.max_steps == 299 and mon.stationary is False


def test_cap_equal_to_the_warmup_is_still_tested():
    # the reduced cases 2 and 3: warm-up 2 of 3 flow-throughs, so the cap (half the run, but
    # never below the warm-up) is the warm-up itself; the windows must be tested there even
    # when the cap step is not a recording step
    for counts, stationary in ((lambda s: 1000, True), (lambda s: 100 + s, False)):
        mon = StationarityMonitor.for_run(warm_steps=62442, steps_per_flow_through=31221,
                                          total_steps=93663)
        assert mon.max_steps == mon.min_steps == 62442 and 62442 % mon.every
        for step in range(1, 62443):
            mon.record(step, counts(step))
        assert mon.sampling_from == 62442
        assert mon.stationary is stationary
        assert mon.relative_change is not None
        assert (mon.relative_change < mon.tolerance) is stationary
