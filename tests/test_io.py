"""Run file (HDF5) and VTK output: what is written reads back, with h5py and with PyVista,
equal to the state it came from; a writer killed with SIGKILL leaves a readable file holding
everything up to its last flush; truncate_after makes a resume neither repeat nor miss."""

import os
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from taichi_shock.io.fields import phi_xz_field
from taichi_shock.io.hdf5 import HDF5Writer, RunFileError
from taichi_shock.io.run_reader import read_run, read_snapshot
from taichi_shock.io.vtk import PVDSeries, VTKWriter, read_pvd, write_vtk_snapshot
from taichi_shock.physics.units import nondimensionalize
from taichi_shock.running.scene import default_scene, loads_scene


@pytest.fixture(scope="module")
def scene_params():
    scene = default_scene()
    return scene, nondimensionalize(scene)


def _state_arrays(seed=0, n=200, holes=(3, 17), force_components=False):
    """A ParticleState filled with random particles (two holes), copied to NumPy."""
    from taichi_shock.engine.state import ParticleState

    rng = np.random.default_rng(seed)
    st = ParticleState(n + 10, force_components=force_components)
    pos = rng.uniform([-25.0, -4.0, -4.0], [45.0, 4.0, 4.0], (n, 3))
    st.add(pos, rng.normal(size=(n, 3)))
    phi = st.phi_v.to_numpy()
    phi[:n] = rng.uniform(0.05, 0.6, n)
    st.phi_v.from_numpy(phi)
    act = st.active.to_numpy()
    act[list(holes)] = 0
    st.active.from_numpy(act)
    if force_components:
        f = st.f_qs.to_numpy()
        f[:n] = rng.normal(size=(n, 3))
        st.f_qs.from_numpy(f)
    return st.to_numpy()


def test_snapshot_roundtrip_h5py_and_read_run(tmp_path, scene_params, cpu64):
    scene, params = scene_params
    arrays = _state_arrays(force_components=True)
    assert len(arrays["position"]) == 198  # the holes are not in the snapshot
    with HDF5Writer(tmp_path, scene, params) as w:
        w.write_snapshot(120, 1.25, arrays)
    # plain h5py, the documented layout
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert f.attrs["format"] == "taichi_shock-run" and f.attrs["version"] == 1
        g = f["snapshots/0000000120"]
        assert g.attrs["step"] == 120 and g.attrs["time"] == 1.25
        for k in ("position", "velocity", "phi_v", "f_qs"):
            assert g[k].dtype == np.float64
            np.testing.assert_array_equal(g[k][()], arrays[k])
        assert g["pid"].dtype == np.int64
        np.testing.assert_array_equal(g["pid"][()], arrays["pid"])
        assert f["domain"].attrs["x_in"] == params.x_in
        assert f["domain"].attrs["x_out"] == params.x_out
        assert f["domain"].attrs["shock_x"] == 0.0
        for k in ("length_m", "velocity_m_s", "time_s", "mass_kg", "force_n", "pressure_pa"):
            assert f["units"].attrs[k] == getattr(params.scales, k)
        assert f["shock"].attrs["phie"] == params.shock.phie
        toml = f["scene"].attrs["toml"]
        assert f["scene"].attrs["output.stats_interval"] == scene.output.stats_interval
    assert loads_scene(toml).to_dict() == scene.to_dict()  # the scene text is complete
    run = read_run(tmp_path)
    snap = run.snapshots[120]
    for k in ("position", "velocity", "phi_v", "pid", "f_qs"):
        np.testing.assert_array_equal(snap[k], arrays[k])
    assert run.snapshot_steps == [120] and run.scene["name"] == scene.name
    np.testing.assert_array_equal(read_snapshot(tmp_path)["position"], arrays["position"])
    with pytest.raises(RunFileError, match="no snapshot at step 7"):
        read_snapshot(tmp_path, 7)


def test_samples_ledger_timings_roundtrip(tmp_path, scene_params):
    scene, params = scene_params
    rng = np.random.default_rng(1)
    written = []
    with HDF5Writer(tmp_path / "run.h5", scene, params) as w:
        for step in (100, 200, 300):
            n = 50 + step // 100
            pos = rng.uniform([-30, -4, -4], [50, 4, 4], (n, 3))
            vel, phi = rng.normal(size=(n, 3)), rng.uniform(0, 0.6, n)
            k = w.append_sample(step, step * 0.01, pos, vel, phi)
            inside = (pos[:, 0] >= params.x_in) & (pos[:, 0] <= params.x_out)
            assert k == inside.sum() and 0 < k < n  # outside [x_in, x_out] left out
            written.append((pos[inside], vel[inside], phi[inside]))
            w.append_ledger(step, inserted=step // 100, deleted=1, active=n)
        w.set_timings({"dem_s": 1.5, "voronoi_s": 0.25, "voronoi_backend": "voro++"})
        with pytest.raises(RunFileError, match="not after"):
            w.append_sample(300, 3.0, pos, vel, phi)
    run = read_run(tmp_path)
    assert list(run.samples.step) == [100, 200, 300]
    np.testing.assert_array_equal(run.samples.time, [1.0, 2.0, 3.0])
    assert run.samples.offset[0] == 0 and run.samples.offset[-1] == len(run.samples.position)
    for l, (pos, vel, phi) in enumerate(written):
        s = run.samples.sample(l)
        np.testing.assert_array_equal(s["position"], pos.astype(np.float32))
        np.testing.assert_array_equal(s["velocity"], vel.astype(np.float32))
        np.testing.assert_array_equal(s["phi_v"], phi.astype(np.float32))
    assert list(run.ledger["inserted"]) == [1, 2, 3] and list(run.ledger["active"]) == [51, 52, 53]
    assert run.timings == {"dem_s": 1.5, "voronoi_s": 0.25, "voronoi_backend": "voro++"}
    assert run.params["dt"] == params.dt


def test_truncate_after_for_resume(tmp_path, scene_params):
    scene, params = scene_params
    pos = np.zeros((4, 3))
    snap = {"position": pos, "velocity": pos, "phi_v": np.zeros(4), "pid": np.arange(4)}
    with HDF5Writer(tmp_path, scene, params) as w:
        for step in range(10, 101, 10):
            w.append_sample(step, step, pos + step, pos, np.zeros(4))
            w.append_ledger(step, 0, 0, 4)
            if step % 20 == 0:
                w.write_snapshot(step, step, snap)
            if step == 40:
                at_checkpoint = w.counts()
    # "killed" after step 100; resume from the checkpoint at step 40
    with HDF5Writer(tmp_path, scene, params, resume=True) as w:
        assert w.n_samples == 10
        w.truncate_after(40, expected=at_checkpoint)
        for step in range(50, 101, 10):
            w.append_sample(step, step, pos + step, pos, np.zeros(4))
            w.append_ledger(step, 0, 0, 4)
            if step % 20 == 0:
                w.write_snapshot(step, step, snap)
        with pytest.raises(RunFileError, match="does not match the checkpoint"):
            w.truncate_after(100, expected=at_checkpoint)
    run = read_run(tmp_path)
    assert list(run.samples.step) == list(range(10, 101, 10))  # none missing, none twice
    assert list(run.ledger["step"]) == list(range(10, 101, 10))
    assert run.snapshot_steps == [20, 40, 60, 80, 100]
    for l in range(len(run.samples)):
        assert np.all(run.samples.sample(l)["position"] == run.samples.step[l])


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from taichi_shock.running.scene import default_scene
    from taichi_shock.physics.units import nondimensionalize
    from taichi_shock.io.hdf5 import HDF5Writer

    def sample(step):
        rng = np.random.default_rng(step)
        n = 3000 + 37 * (step % 11)
        return rng.uniform(-19, 39, (n, 3)), rng.normal(size=(n, 3)), rng.uniform(0, .6, n)

    if __name__ == "__main__":
        scene = default_scene()
        w = HDF5Writer(sys.argv[1], scene, nondimensionalize(scene))
        step = 0
        while True:  # write until killed; a line after each completed (flushed) call
            step += 1
            pos, vel, phi = sample(step)
            w.append_sample(step, 0.5 * step, pos, vel, phi)
            w.append_ledger(step, step, 0, len(pos))
            if step % 4 == 0:
                w.write_snapshot(step, 0.5 * step, {"position": pos, "velocity": vel,
                                                    "phi_v": phi, "pid": np.arange(len(pos))})
                w.set_timings({"dem_s": float(step)})
            print(step, flush=True)
""")


@pytest.mark.parametrize("kill_after", [2, 23])
def test_sigkill_leaves_readable_file(tmp_path, kill_after):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    last = 0
    try:
        for line in proc.stdout:
            if line.strip().isdigit():
                last = int(line)
                if last >= kill_after:
                    break  # the writer is busy with the next records: kill it mid-write
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL and last >= kill_after
    with h5py.File(tmp_path / "run.h5", "r") as f:  # plain h5py opens it
        assert f.attrs["format"] == "taichi_shock-run"
    run = read_run(tmp_path)
    n = len(run.samples)
    assert n >= last  # every flushed record is there ...
    assert list(run.samples.step) == list(range(1, n + 1))  # ... in order, none torn
    assert len(run.ledger["step"]) >= last
    sys.path.insert(0, str(tmp_path))
    try:
        import writer as wmod
    finally:
        sys.path.pop(0)
        sys.modules.pop("writer", None)
    for l in range(n):
        pos, vel, phi = wmod.sample(l + 1)
        s = run.samples.sample(l)
        np.testing.assert_array_equal(s["position"], pos.astype(np.float32))
        np.testing.assert_array_equal(s["phi_v"], phi.astype(np.float32))
    flushed = list(range(4, last + 1, 4))
    assert run.snapshot_steps[: len(flushed)] == flushed
    assert all(s % 4 == 0 and s <= n for s in run.snapshot_steps)
    for step in run.snapshot_steps:
        pos, vel, phi = wmod.sample(step)
        np.testing.assert_array_equal(run.snapshots[step]["velocity"], vel)
    if last >= 4:
        assert run.timings["dem_s"] >= 4 * (last // 4)


def test_vtk_series_roundtrip_pyvista(tmp_path, scene_params, cpu64):
    import pyvista as pv

    scene, params = scene_params
    snaps = {10: _state_arrays(seed=2), 20: _state_arrays(seed=3, holes=(0,))}
    w = VTKWriter(tmp_path, params)
    for step, a in snaps.items():
        w.write_snapshot(step, 0.1 * step, a)
    reader = pv.get_reader(str(tmp_path / "vtk" / "particles.pvd"))
    assert reader.time_values == [1.0, 2.0]
    for step, a in snaps.items():
        reader.set_active_time_value(0.1 * step)
        mesh = reader.read()[0]
        np.testing.assert_array_equal(mesh.points, a["position"])
        np.testing.assert_array_equal(mesh.point_data["velocity"], a["velocity"])
        np.testing.assert_array_equal(mesh.point_data["phi_v"], a["phi_v"])
        np.testing.assert_array_equal(mesh.point_data["id"], a["pid"])
        assert mesh.n_cells == len(a["position"])  # one vertex per particle: ParaView draws it
        img = pv.read(tmp_path / "vtk" / f"phi_xz_{step:010d}.vti")
        field = phi_xz_field(a["position"], a["phi_v"], params)
        np.testing.assert_array_equal(img.cell_data["count"], field.count.ravel())
        np.testing.assert_allclose(img.cell_data["phi_v"], field.phi.ravel(), equal_nan=True)
        # cell (ix, iz) of the image sits at that bin's centre
        c = img.cell_centers().points.reshape(field.phi.shape + (3,))
        np.testing.assert_allclose(c[0, :, 0], 0.5 * (field.x_edges[1:] + field.x_edges[:-1]))
        np.testing.assert_allclose(c[:, 0, 2], 0.5 * (field.z_edges[1:] + field.z_edges[:-1]))
    # resume: reopen, drop step 20, add it again via the stateless function
    w2 = VTKWriter(tmp_path, params, resume=True)
    assert sorted(w2.particles.entries) == [10, 20]
    w2.truncate_after(10)
    assert not (tmp_path / "vtk" / "particles_0000000020.vtp").exists()
    write_vtk_snapshot(tmp_path / "vtk", 30, 3.0, snaps[20], params)
    assert sorted(read_pvd(tmp_path / "vtk" / "particles.pvd")) == [10, 30]
    assert sorted(PVDSeries(tmp_path / "vtk" / "phi_xz.pvd", resume=True).entries) == [10, 30]


def test_phi_field_is_mean_over_y_in_bins():
    rng = np.random.default_rng(4)
    dom = {"x_in": -5.0, "x_out": 5.0, "width": 4.0}
    pos = rng.uniform([-6, -2, -2], [6, 2, 2], (500, 3))
    phi = rng.uniform(0, 0.6, 500)
    f = phi_xz_field(pos, phi, dom, bin_d=1.0)
    assert f.phi.shape == (4, 10)
    for iz in range(4):
        for ix in range(10):
            sel = ((pos[:, 0] >= f.x_edges[ix]) & (pos[:, 0] < f.x_edges[ix + 1])
                   & (pos[:, 2] >= f.z_edges[iz]) & (pos[:, 2] < f.z_edges[iz + 1]))
            assert f.count[iz, ix] == sel.sum()
            if sel.any():
                assert f.phi[iz, ix] == pytest.approx(phi[sel].mean(), rel=1e-12)
            else:
                assert np.isnan(f.phi[iz, ix])
    inside = (pos[:, 0] >= -5) & (pos[:, 0] <= 5)
    assert f.count.sum() == inside.sum()


def test_truncate_outputs_and_foreign_file(tmp_path, scene_params):
    from taichi_shock.io import truncate_outputs
    from taichi_shock.io.images import ImageWriter

    scene, params = scene_params
    rng = np.random.default_rng(5)
    a = {"position": rng.uniform([-20, -4, -4], [40, 4, 4], (300, 3)),
         "velocity": np.zeros((300, 3)), "phi_v": rng.uniform(0, 0.5, 300),
         "pid": np.arange(300)}
    vw, iw = VTKWriter(tmp_path, params), ImageWriter(tmp_path, params, size=(200, 80))
    for step in (10, 20, 30):
        vw.write_snapshot(step, step, a)
        iw.write_snapshot(step, step, a)
    truncate_outputs(tmp_path, 15)
    assert sorted(read_pvd(tmp_path / "vtk" / "particles.pvd")) == [10]
    assert sorted(read_pvd(tmp_path / "vtk" / "phi_xz.pvd")) == [10]
    assert sorted(p.name for p in (tmp_path / "vtk").glob("*_*.vt?")) == \
        ["particles_0000000010.vtp", "phi_xz_0000000010.vti"]
    assert [p.name for p in (tmp_path / "images").glob("*.png")] == ["phi_xz_0000000010.png"]
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(RunFileError, match="not a taichi_shock-run file"):
        HDF5Writer(other, scene, params, resume=True)
    with pytest.raises(RunFileError, match="not a taichi_shock-run file"):
        read_run(other)


def test_live_run_file_readable_from_another_process(tmp_path, scene_params):
    scene, params = scene_params
    code = ("import sys; from taichi_shock.io.run_reader import read_run; "
            "r = read_run(sys.argv[1]); print(len(r.samples), r.snapshot_steps)")
    with HDF5Writer(tmp_path, scene, params) as w:
        w.append_sample(5, 0.5, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3))
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.split("\n")[-2] == "1 []"  # the writer's lock does not block readers
