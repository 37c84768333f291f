"""One isolated particle through the shock (``taichi-shock particle``): impulses against the
closed forms of docs/model.md, relaxation to the post-shock gas, the CLI contract."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_shock.cli import main
from taichi_shock.physics.forces.quasi_steady import stokes_relaxation_time
from taichi_shock.physics.forces.single_particle import (
    HISTORY_COLUMNS,
    SingleParticle,
    case_parameters,
    simulate,
)


@pytest.mark.parametrize("case", [1, 2, 3])
def test_frozen_impulses_equal_closed_forms(arch, case):
    """v = u0 held: Int f_pg dt = -(p1 - p0)/(rho_p u_s), Int f_iu dt = rho1 (u1 - u0)/(2 rho_p)
    to 1e-4 relative (pg converges as (u0 dt)^2: 2.5e-5 at dt = 0.005; iu is exact)."""
    hist = simulate(case, frozen=True, duration=10.0, dt=0.005)
    imp, closed = hist.impulses(), hist.closed_forms()
    g, rho_p = hist.params.gas, hist.params.rho_p
    assert closed["frozen_closed_form_pg"] == pytest.approx(-(g.p1 - g.p0) / (rho_p * g.u0))
    assert imp["impulse_pg"] == pytest.approx(closed["frozen_closed_form_pg"], rel=1e-4)
    assert imp["impulse_iu"] == pytest.approx(closed["frozen_closed_form_iu"], rel=1e-4)
    assert imp["impulse_pg"] < 0 and imp["impulse_iu"] < 0 and imp["impulse_qs"] < 0
    np.testing.assert_array_equal(hist["vx"], g.u0)
    # the components add up to the total at every step (no contacts here)
    np.testing.assert_allclose(hist["f_total"], hist["f_qs"] + hist["f_pg"] + hist["f_iu"],
                               rtol=1e-13, atol=1e-16)
    # nothing acts before the shock reaches the particle's front (t = 0.5)
    before = hist["t"] < 0.5 - 1e-9
    np.testing.assert_array_equal(hist["f_total"][before], 0.0)


def test_free_particle_relaxes_to_u1(arch):
    """A free particle behind the shock ends at the post-shock gas velocity u1. Viscosity raised
    (nu_g = 0.05 d a0) so the relaxation takes ~10 d/a0 instead of ~3000; the laws are the same."""
    p = dataclasses.replace(case_parameters(1, dt=0.05), nu_g=0.05)
    tau = stokes_relaxation_time(p.rho_p, p.gas.rho1, p.nu_g)
    hist = SingleParticle(p).run(25.0 * tau)
    g = p.gas
    v = hist["vx"]
    assert v[0] == g.u0
    assert abs(v[-1] - g.u1) < 1e-8
    after = hist["t"] > 2.0  # inviscid phase over: monotone approach from above
    assert np.all(np.diff(v[after]) <= 0) and np.all(v[after] > g.u1)
    # velocity Verlet: the trapezoid impulse of the total force is the velocity change
    assert hist.impulse("f_total") == pytest.approx(v[-1] - v[0], rel=1e-12)
    assert hist.impulse("f_total") == pytest.approx(g.u1 - g.u0, rel=1e-7)


def test_free_particle_real_viscosity_decelerates_toward_u1(arch):
    """Paper parameters, isolated (phi_v = 0): the inviscid kick happens within a few d/a0,
    after which the quasi-steady drag alone keeps slowing the particle toward u1."""
    hist = simulate(1, duration=20.0, dt=0.01)
    g = hist.params.gas
    v, t = hist["vx"], hist["t"]
    assert np.all(np.diff(v) <= 1e-15) and np.all(v > g.u1)
    imp = hist.impulses()
    assert v[-1] - v[0] == pytest.approx(imp["impulse_total"], rel=1e-12)
    late = t > 10.0
    np.testing.assert_allclose(hist["f_pg"][late], 0.0, atol=0.0)
    # the kernel decays as exp(-2 t): exp(-2 (10 - 1.5)) = 4e-8
    assert np.max(np.abs(hist["f_iu"][late])) < 1e-7 * np.max(np.abs(hist["f_iu"]))
    assert np.all(hist["f_qs"][late] < 0)


def test_particle_cli_json_and_files(cpu64, tmp_path, capsys):
    out = tmp_path / "p"
    rc = main(["particle", "--case", "2", "--frozen", "--json", "--out", str(out),
               "--duration", "8", "--dt", "0.01", "--arch", "cpu"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    for k in ("impulse_pg", "impulse_iu", "impulse_qs", "impulse_total"):
        assert isinstance(res[k], float)
    assert res["impulse_total"] == pytest.approx(
        res["impulse_pg"] + res["impulse_iu"] + res["impulse_qs"], rel=1e-12)
    assert res["impulse_iu"] == pytest.approx(res["frozen_closed_form_iu"], rel=1e-6)
    assert res["impulse_pg"] == pytest.approx(res["frozen_closed_form_pg"], rel=3e-4)
    csv = np.loadtxt(out / "force_history.csv", delimiter=",", skiprows=1)
    assert csv.shape == (801, len(HISTORY_COLUMNS))
    header = (out / "force_history.csv").read_text().splitlines()[0]
    assert header == ",".join(HISTORY_COLUMNS)
    assert (out / "force_history.png").stat().st_size > 10_000
    assert json.loads((out / "impulses.json").read_text())["impulse_pg"] == res["impulse_pg"]


@pytest.mark.parametrize("argv", [["--duration", "-1"], ["--dt", "0"], ["--case", "4"],
                                  ["--dt", "5", "--duration", "1"]])
def test_particle_cli_rejects_bad_input(tmp_path, argv):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(["particle", "--out", str(tmp_path), *argv]))
    assert exc.value.code == 2


@pytest.mark.parametrize("case, duration", [(1, 400.0), (3, 2200.0)])
def test_representative_particle_relaxation_distance(cpu64, case, duration):
    """One particle with phi from continuity (docs/model.md section 3) relaxes where the
    reproduction report says it does, beside the DEM's lengths (tools/reproduce.py); a step
    twice the documented one moves the distance by well under 1 d."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import reproduce

    hist = simulate(case, duration=duration, dt=0.1 if case == 3 else 0.04,
                    unset_phi_v="continuity")
    x5 = hist.relaxation_distance(0.05)
    assert x5 == pytest.approx(reproduce.REPRESENTATIVE_RELAX[case], abs=1.0)
    x1 = hist.relaxation_distance(0.01)
    assert x1 == pytest.approx(reproduce.REPRESENTATIVE_RELAX_1PCT[case], abs=1.0)
    assert np.isnan(hist.relaxation_distance(1e-6))  # not reached inside the history
