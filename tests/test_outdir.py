"""The output folder's checks, its lock, and the provenance record (no simulation)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from cam_push.studies import files as _files
from cam_push.studies import outdir, provenance


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_the_lock_is_exclusive_nested_and_released(tmp_path):
    with outdir.OutputLock(tmp_path, "sweep") as lock:
        info = json.loads(lock.path.read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        assert info["command"] == "sweep" and info["started"]
        with outdir.OutputLock(tmp_path, "sweep"):  # the same process again: nested
            pass
        assert lock.path.exists()  # released by the outermost holder only
        other = subprocess.run(
            [
                sys.executable,
                "-c",
                "import sys; from cam_push.studies import outdir\n"
                "try:\n    outdir.OutputLock(sys.argv[1]).acquire()\n"
                "except outdir.OutDirError as e:\n    print(e); sys.exit(2)",
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
        )
        assert other.returncode == 2
        assert f"in use by cam-push sweep (pid {os.getpid()} since " in other.stdout
    assert not lock.path.exists()


def test_a_stale_lock_is_taken_over_and_another_hosts_is_not(tmp_path):
    path = tmp_path / outdir.LOCK_NAME
    path.write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname()}))
    logs = []
    with outdir.OutputLock(tmp_path, log=logs.append) as lock:
        assert lock.stale is not None and "is gone; taking over" in logs[0]
        assert json.loads(path.read_text())["pid"] == os.getpid()
    path.write_text(json.dumps({"pid": 1, "host": "elsewhere", "command": "tune"}))
    with pytest.raises(outdir.OutDirError) as e:
        outdir.OutputLock(tmp_path).acquire()
    assert "(pid 1 on elsewhere)" in str(e.value) and f"delete {path}" in str(e.value)
    path.write_text("")  # a run killed between creating and writing it, long ago
    os.utime(path, (0, 0))
    with outdir.OutputLock(tmp_path):
        pass
    assert not path.exists()


def test_prepare_creates_checks_and_cleans_up(tmp_path):
    out = tmp_path / "a" / "b"
    assert outdir.prepare(out) == out and out.is_dir() and not list(out.iterdir())
    top = outdir.first_missing(tmp_path / "c" / "d")
    assert top == tmp_path / "c"
    outdir.prepare(tmp_path / "c" / "d")
    outdir.remove_created(tmp_path / "c" / "d", top)  # empty: removed up to what it created
    assert not (tmp_path / "c").exists() and tmp_path.exists()
    (tmp_path / "f").write_text("x")
    with pytest.raises(outdir.OutDirError, match="exists and is not a directory"):
        outdir.prepare(tmp_path / "f")
    with pytest.raises(outdir.OutDirError, match=r"^--out: cannot create .*f/g \(Not a direc"):
        outdir.prepare(tmp_path / "f" / "g")


def test_signals_raise_interrupted_and_restore_the_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(outdir.Interrupted) as e, outdir.signals_raise():
        os.kill(os.getpid(), signal.SIGTERM)
        signal.sigtimedwait([], 0)  # (the handler runs at the next bytecode)
    assert e.value.exit_code == 143 and e.value.name == "SIGTERM"
    assert isinstance(e.value, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGTERM) == before
    wrapped = ImportError("initialization failed")
    wrapped.__cause__ = outdir.Interrupted(signal.SIGINT)
    assert outdir.interruption(wrapped).exit_code == 130  # a C extension's wrapper
    assert outdir.interruption(ValueError("x")) is None


def test_provenance_names_what_differs():
    rec = provenance.record()
    assert provenance.difference(rec, rec) is None
    assert provenance.difference(None, rec).startswith("unknown code (no provenance recorded)")
    other = json.loads(json.dumps(rec))
    other["code"] |= {"commit": "a" * 40, "dirty": False}
    other["versions"]["jax"] = "0.0.1"
    other["precision"]["dtype"] = "float32"
    diff = provenance.difference(other, rec)
    assert diff.startswith("commit aaaaaaa vs ") and "jax 0.0.1 vs " in diff
    assert "precision float32/" in diff
    moved = json.loads(json.dumps(rec))
    moved["device"] = {"kind": "NVIDIA H100 80GB HBM3"}  # the device is not part of the key
    assert provenance.difference(moved, rec) is None
    assert len(provenance.source_digest()) == 16


def test_strict_json_and_parquet_metadata(tmp_path):
    import numpy as np
    import pandas as pd

    data = {"a": float("nan"), "b": [float("inf"), 1.5], "c": np.float32(2.5), "d": (1, 2)}
    assert json.loads(_files.dumps(data)) == {"a": None, "b": [None, 1.5], "c": 2.5, "d": [1, 2]}
    _files.write_json(tmp_path / "x.json", data)
    assert "NaN" not in (tmp_path / "x.json").read_text()
    df = pd.DataFrame({"t": [0.0, 1.0], "x": [1, 2]})
    _files.write_parquet(tmp_path / "x.parquet", df, provenance={"k": 1}, units={"t": "s"})
    import pyarrow.parquet as pq

    schema = pq.read_schema(tmp_path / "x.parquet")
    assert schema.field("t").metadata == {b"unit": b"s"} and not schema.field("x").metadata
    assert _files.read_provenance(tmp_path / "x.parquet") == {"k": 1}
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "x.parquet"), df)
