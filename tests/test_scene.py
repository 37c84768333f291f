"""Scene loading and validation: every problem named by its key (or TOML line), exit code 2."""

import dataclasses
from pathlib import Path

import pytest

from taichi_shock import cli
from taichi_shock.running.scene import (
    SCHEMA,
    Scene,
    SceneError,
    default_scene,
    load_scene,
    loads_scene,
    schema_markdown,
)

REPO = Path(__file__).resolve().parents[1]

# (scene text, text that must appear in the message: the key, or the TOML line)
INVALID = [
    ("[gas]\nphio = 0.1\n", "gas.phio"),  # unknown key ...
    ("[gas]\nphio = 0.1\n", "did you mean 'gas.phi0'"),  # ... with the nearest valid key
    ("[particle]\nrestitution = 0.5\n", "particle"),  # unknown table
    ("[particles]\nrestitution = 0.0\n", "particles.restitution"),  # e outside (0, 1]
    ("[particles]\nrestitution = 1.2\n", "particles.restitution"),
    ("[gas]\nphi0 = 0.0\n", "gas.phi0"),  # phi0 outside (0, 0.5]
    ("[gas]\nphi0 = 0.6\n", "gas.phi0"),
    ("[gas]\nphi0 = 0.4\n", "gas.phi0"),  # valid range, but above the inserter's limit
    ("[domain]\nupstream_d = -5\n", "domain.upstream_d"),  # non-positive lengths
    ("[domain]\ndownstream_d = 0\n", "domain.downstream_d"),
    ("[domain]\nwidth_d = 2.0\n", "domain.width_d"),  # narrower than the neighbour cells
    ("[particles]\ndiameter_m = -1e-4\n", "particles.diameter_m"),
    ("[particles]\npoisson_ratio = 0.5\n", "particles.poisson_ratio"),
    ("[particles]\nyoungs_modulus_pa = \"70GPa\"\n", "particles.youngs_modulus_pa"),  # type
    ("[numerics]\nsteps = 10.5\n", "numerics.steps"),  # wrong type
    ("[numerics]\narch = \"gpu\"\n", "numerics.arch"),  # not a choice
    ("[numerics]\nprecision = \"f16\"\n", "numerics.precision"),
    ("[numerics]\ndt_s = 1e-6\n", "numerics.dt_s"),  # dt too large for the Hertz contact
    ("[voronoi]\ninterval = 0\n", "voronoi.interval"),
    ("[voronoi]\nbackend = \"qhull\"\n", "voronoi.backend"),
    ("[output]\nvtk = \"yes\"\n", "output.vtk"),
    ("[gas]\ngamma = 1.0\n", "gas.gamma"),
    ("[gas]\nmach = 0.2\nphi0 = 0.001\ndensity_ratio = 1.0\n", "gas"),  # no shock forms
    ("[inflow]\nbatch_width_d = 60\n", "inflow.batch_width_d"),  # longer than upstream
    ("[numerics]\nwarmup_flow_throughs = 5.0\nflow_throughs = 2.0\n",
     "numerics.warmup_flow_throughs"),
    ("[gas]\nphi0 = 0.1\n[gas]\nphi0 = 0.2\n", "line 3"),  # TOML syntax error, with its line
    ("[gas\nphi0 = 0.1\n", "line 1"),
    ("gas = 3\n", "gas"),  # a table given as a value
    ("[numerics]\nneighbor_skin_d = 0\n", "numerics.neighbor_skin_d: 0.0 is outside the "
     "allowed range (0, 2]"),  # a zero skin: no list could be built
    ("[numerics]\nmax_overlap_d = 0\n", "numerics.max_overlap_d"),
]

# names that would leave the output folder or be no folder at all
BAD_NAMES = ["../x", "/x", "", ".", "..", "a/b", "a b", "x\\y", "runs/../../etc", "n" * 101]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_scene_name_must_be_a_plain_file_name(tmp_path, capsys, name):
    path = tmp_path / "bad.toml"
    path.write_text(f"[scene]\nname = '{name}'\n")  # a TOML literal string
    assert cli.main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "scene.name" in err and "A-Z a-z 0-9 . _ -" in err, err
    with pytest.raises(SceneError, match="scene.name"):
        default_scene().with_overrides({"scene.name": name})


def test_plain_names_are_valid():
    for name in ("default", "case1_reduced_e0.7", "resume-tiny", "A.b-c_9", ".hidden"):
        assert default_scene().with_overrides({"scene.name": name}).name == name


@pytest.mark.parametrize("text,needle", INVALID)
def test_invalid_scene_exit_2_names_key(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    before = set(tmp_path.iterdir())
    rc = cli.main(["validate", str(path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err, err
    assert set(tmp_path.iterdir()) == before  # nothing written


def test_all_problems_reported_together():
    with pytest.raises(SceneError) as exc:
        loads_scene("[gas]\nphi0 = 2\n[particles]\nrestitution = -1\nfoo = 1\n")
    joined = "\n".join(exc.value.problems)
    assert len(exc.value.problems) == 3
    for key in ("gas.phi0", "particles.restitution", "particles.foo"):
        assert key in joined


def test_valid_scene_exit_0(tmp_path, capsys):
    path = tmp_path / "ok.toml"
    path.write_text("[particles]\nrestitution = 1.0\n[gas]\nphi0 = 0.05\n")
    assert cli.main(["validate", str(path)]) == 0


def test_default_scene_and_frozen():
    s = default_scene()
    assert isinstance(s, Scene)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.gas.phi0 = 0.2
    # defaults are the paper's Tables I and II
    d = Scene()
    assert d.particles.diameter_m == 100e-6 and d.particles.youngs_modulus_pa == 70e9
    assert d.gas.kinematic_viscosity_m2_s == pytest.approx(5e-6)
    assert d.gas.sound_speed_m_s == pytest.approx(343.11)


def test_round_trip_and_overrides():
    s = default_scene()
    again = loads_scene(s.to_toml())
    assert again == s
    t = s.with_overrides({"particles.restitution": 0.4})
    assert t.particles.restitution == 0.4 and s.particles.restitution == 0.7
    with pytest.raises(SceneError, match="particles.restitutoin"):
        s.with_overrides({"particles.restitutoin": 0.4})


def test_repository_scenes_are_valid():
    for path in sorted((REPO / "scenes").glob("**/*.toml")):
        load_scene(path)


def test_docs_scenes_md_is_generated_from_schema():
    doc = (REPO / "docs" / "scenes.md").read_text()
    assert doc.strip() == schema_markdown().strip(), "run: taichi-shock scene-doc > docs/scenes.md"
    for keys in SCHEMA.values():
        for k in keys:
            assert f"`{k.name}`" in doc


def test_units_applied_once():
    from taichi_shock.physics.units import nondimensionalize

    nd = nondimensionalize(Scene())
    assert nd.gas.u0 == 1.0 and nd.rho_p == 100.0
    # nu_g = 0.05 cm^2/s over d a0 = 1e-4 m * 343.11 m/s
    assert nd.nu_g == pytest.approx(5e-6 / (1e-4 * 343.11))
    assert nd.dt_s == pytest.approx(0.1 * 9.717e-8, rel=1e-3)
    assert nd.flow_through_time == pytest.approx(50 + 150 / nd.gas.u1)
