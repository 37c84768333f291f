"""Multiphase shock relations against the paper's Table III (docs/model.md)."""

import json
import subprocess
import sys

import pytest

from taichi_shock.physics.shock import MultiphaseShock, ShockError

# case: (phi0, delta) -> printed digits of Table III (docs/model.md: case 1 phie is 0.5648,
# the paper's 0.5658 is a misprint since 0.1 / 0.1771 = 0.5647).
TABLE_III = {
    1: ((0.10, 1.0), dict(Ms=3.662, ue_u0=0.1771, phie=0.5648, rhoe_rho0=11.68, pe_p0=13.56,
                          rho_p_rhoe=8.56)),
    2: ((0.05, 1.0), dict(Ms=2.748, ue_u0=0.1950, phie=0.2564, rhoe_rho0=6.551, pe_p0=7.705,
                          rho_p_rhoe=15.27)),
    3: ((0.10, 0.0), dict(Ms=3.132, ue_u0=0.3265, phie=0.3063, rhoe_rho0=3.974, pe_p0=11.28,
                          rho_p_rhoe=25.16)),
}


def _digits(printed: float) -> int:
    s = repr(printed)
    return len(s.split(".")[1]) if "." in s else 0


@pytest.mark.parametrize("case", sorted(TABLE_III))
def test_table_iii_to_printed_digits(case):
    (phi0, delta), expected = TABLE_III[case]
    s = MultiphaseShock.solve(phi0, delta, rho_ratio=100.0, gamma=1.4, mach=1.0)
    got = s.to_dict()
    for key, printed in expected.items():
        nd = _digits(printed)
        assert round(got[key], nd) == pytest.approx(printed, abs=1e-12), (case, key, got[key])


def test_consistency_relations():
    s = MultiphaseShock.solve(0.1, 1.0)
    assert s.phie == pytest.approx(s.phi0 / s.ue_u0)
    # mass flux of gas across the shock: rho (1 - phi) u is conserved
    assert s.rhoe_rho0 * (1 - s.phie) * s.ue_u0 == pytest.approx(1 - s.phi0)
    g = s.gas_states()
    assert g.p0 == pytest.approx(1 / 1.4)
    assert g.u1 == pytest.approx(0.1771, abs=1e-4)
    # u1 in SI for case 1: 60.76 m/s (docs/model.md)
    assert g.u1 * 343.11 == pytest.approx(60.76, abs=0.02)


def test_dilute_limit_is_weak():
    s = MultiphaseShock.solve(1e-4, 1.0)
    assert s.ue_u0 > 0.9  # tiny loading: almost no jump


@pytest.mark.parametrize("args", [dict(phi0=0.0, delta=1), dict(phi0=1.0, delta=1),
                                  dict(phi0=-0.1, delta=1), dict(phi0=0.1, delta=-1),
                                  dict(phi0=0.1, delta=1, rho_ratio=0.0),
                                  dict(phi0=1e-4, delta=1, rho_ratio=1.0, mach=0.5)])
def test_bad_states_raise(args):
    with pytest.raises(ShockError):
        MultiphaseShock.solve(**args)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "taichi_shock.cli", *args],
                          capture_output=True, text=True)


def test_shock_cli_json():
    r = _cli("shock", "--phi0", "0.1", "--delta", "1", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("Ms", "gamma_mix", "ue_u0", "phie", "rhoe_rho0", "pe_p0"):
        assert k in d
    assert d["Ms"] == pytest.approx(3.662, abs=5e-4)


def test_shock_cli_text_and_errors():
    r = _cli("shock", "--phi0", "0.05", "--delta", "1", "--rho-ratio", "100", "--gamma", "1.4",
             "--mach", "1")
    assert r.returncode == 0 and "phie" in r.stdout and "0.2564" in r.stdout
    for bad in (["--phi0", "0", "--delta", "1"], ["--phi0", "1", "--delta", "1"],
                ["--phi0", "1e-5", "--delta", "1", "--rho-ratio", "1", "--mach", "0.5"],
                ["--phi0", "abc", "--delta", "1"]):
        r = _cli("shock", *bad)
        assert r.returncode == 2, (bad, r.stdout, r.stderr)
        assert r.stderr.strip()
