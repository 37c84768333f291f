"""Checkpoints: bitwise round trip, RNG state in meta, keep-last-K, and refusal of torn,
truncated or corrupted files with a clear message and a fallback to the previous good one."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

from taichi_shock.io.checkpoint import (
    CheckpointError,
    checkpoint_path,
    list_checkpoints,
    load_latest_checkpoint,
    read_checkpoint,
    restore_rng,
    rng_state,
    write_checkpoint,
)


def _arrays(seed):
    rng = np.random.default_rng(seed)
    return {
        "position": rng.normal(size=(57, 3)),
        "pid": rng.integers(0, 2**62, 57, dtype=np.int64),
        "active": np.ones(57, np.int32),
        "iu_history": rng.normal(size=(57, 2)).astype(np.float32),
        "empty": np.zeros((0, 3)),
        "scalar": np.float64(np.pi),
    }


def test_roundtrip_is_bitwise_and_keeps_rng(tmp_path):
    rng = np.random.default_rng(7)
    rng.random(13)
    meta = {"step": 400, "time": 0.1 + 0.2, "rng": rng_state(rng), "ledger": {"inserted": 5},
            "tiny": 5e-324, "big_int": 2**100, "nested": [1.0, [2, "x"]]}
    arrays = _arrays(0)
    p = write_checkpoint(tmp_path, 400, arrays, meta)
    assert p == checkpoint_path(tmp_path, 400) and p.exists()
    ck = load_latest_checkpoint(tmp_path)
    assert ck.step == 400 and ck.path == p
    assert ck.meta == json.loads(json.dumps(meta))
    assert ck.meta["time"] == 0.1 + 0.2  # floats exactly
    for k, a in arrays.items():
        assert ck.arrays[k].dtype == np.asarray(a).dtype and ck.arrays[k].shape == np.shape(a)
        assert ck.arrays[k].tobytes() == np.asarray(a).tobytes()
    again = restore_rng(ck.meta["rng"])
    np.testing.assert_array_equal(again.random(100), rng.random(100))
    got_arrays, got_meta = ck  # unpacks as (arrays, meta)
    assert got_meta is ck.meta and got_arrays is ck.arrays
    # numpy's own state dict is JSON-serialisable as is (PCG64), and restorable
    ck2 = read_checkpoint(write_checkpoint(tmp_path, 401, {}, {"rng": rng.bit_generator.state}))
    g = np.random.default_rng()
    g.bit_generator.state = ck2.meta["rng"]
    np.testing.assert_array_equal(g.random(5), rng.random(5))


def test_meta_must_be_json(tmp_path):
    with pytest.raises(TypeError, match="JSON"):
        write_checkpoint(tmp_path, 1, {}, {"bad": np.zeros(3)})
    assert list_checkpoints(tmp_path) == []  # nothing half-written left behind
    assert not any(tmp_path.iterdir())


def test_keeps_the_last_k(tmp_path):
    for step in range(100, 700, 100):
        write_checkpoint(tmp_path, step, _arrays(step), {"step": step}, keep=3)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [400, 500, 600]
    assert load_latest_checkpoint(tmp_path).step == 600


def _three(tmp_path):
    for step in (100, 200, 300):
        write_checkpoint(tmp_path, step, _arrays(step), {"step": step})
    return checkpoint_path(tmp_path, 300)


def _flip_byte(path, where):
    data = bytearray(path.read_bytes())
    data[where] ^= 0x40
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["payload", "header", "digest", "truncated", "empty",
                                    "extended", "magic"])
def test_damaged_latest_is_refused_and_previous_used(tmp_path, damage):
    latest = _three(tmp_path)
    size = latest.stat().st_size
    if damage == "payload":
        _flip_byte(latest, size - 100)
    elif damage == "header":
        _flip_byte(latest, 30)
    elif damage == "digest":
        _flip_byte(latest, size - 1)
    elif damage == "truncated":
        with open(latest, "r+b") as fh:
            fh.truncate(size // 2)
    elif damage == "empty":
        latest.write_bytes(b"")
    elif damage == "extended":
        with open(latest, "ab") as fh:
            fh.write(b"\0" * 10)
    elif damage == "magic":
        _flip_byte(latest, 0)
    with pytest.raises(CheckpointError) as exc:
        read_checkpoint(latest)
    msg = str(exc.value)
    assert latest.name in msg
    assert any(w in msg for w in ("truncated", "corrupted", "not a taichi_shock"))
    with pytest.warns(UserWarning, match=f"refusing checkpoint .*{latest.name}"):
        ck = load_latest_checkpoint(tmp_path)
    assert ck.step == 200 and ck.meta == {"step": 200}
    assert ck.arrays["position"].tobytes() == _arrays(200)["position"].tobytes()


def test_all_damaged_or_none(tmp_path):
    assert load_latest_checkpoint(tmp_path / "missing") is None
    assert load_latest_checkpoint(tmp_path) is None
    _three(tmp_path)
    for _, p in list_checkpoints(tmp_path):
        _flip_byte(p, p.stat().st_size - 50)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(CheckpointError, match="no usable checkpoint") as exc:
            load_latest_checkpoint(tmp_path)
    for s in (100, 200, 300):
        assert f"ckpt_{s:010d}" in str(exc.value)


KILLED_WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from taichi_shock.io.checkpoint import write_checkpoint

    step = 0
    big = np.random.default_rng(0).normal(size=(400_000, 3))  # ~10 MB per checkpoint
    while True:
        step += 1
        big[0, 0] = step
        write_checkpoint(sys.argv[1], step, {"x": big}, {"step": step}, keep=2)
        print(step, flush=True)
""")


def test_killed_writer_never_leaves_a_torn_checkpoint(tmp_path):
    script = tmp_path / "w.py"
    script.write_text(KILLED_WRITER)
    d = tmp_path / "ck"
    proc = subprocess.Popen([sys.executable, str(script), str(d)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    last = 0
    try:
        for line in proc.stdout:
            last = int(line)
            if last >= 3:
                break  # kill while the next checkpoint is being written
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checkpoint on disk may be refused
        ck = load_latest_checkpoint(d)
    assert ck.step >= last and ck.arrays["x"][0, 0] == ck.step
    # a temporary file the killed writer may have left is never listed, and is cleaned up
    (d / ".ckpt_0000000099.tsck.tmp-1").write_bytes(b"partial")
    assert all(p.name.startswith("ckpt_") for _, p in list_checkpoints(d))
    write_checkpoint(d, ck.step + 1, {}, {})
    assert not list(d.glob(".*tmp*"))
