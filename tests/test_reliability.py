"""Faults and hostile conditions: dying workers, Ctrl-C, a full disk, determinism of outputs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from homog_cli.batch import RESULTS_NAME, run_batch
from homog_cli.cli import main
from homog_cli.config import Config, PipelineConfig
from homog_cli.errors import HomogError
from homog_cli.io import read_manifest

from conftest import SUITE

FAST = Config(pipeline=PipelineConfig(escalate=False))


def _lines(folder):
    return [json.loads(line) for line in (Path(folder) / RESULTS_NAME).read_text().splitlines()]


@pytest.mark.slow
def test_a_worker_that_dies_is_retried_once_then_failed_and_the_batch_finishes(tmp_path, monkeypatch):
    rows = read_manifest(SUITE / "manifest.csv")[:5]
    monkeypatch.setenv("HOMOG_FAULT_CRASH_ID", rows[2]["id"])
    s = run_batch(rows, FAST, tmp_path / "out", workers=2)
    recs = {r["id"]: r for r in _lines(tmp_path / "out")}
    assert sorted(recs) == sorted(r["id"] for r in rows)  # every pair, once
    assert recs[rows[2]["id"]]["status"] == "failed" and "died" in recs[rows[2]["id"]]["error"]
    assert all(recs[r["id"]]["status"] == "ok" for r in rows if r["id"] != rows[2]["id"])
    assert s.failed == 1


@pytest.mark.slow
def test_ctrl_c_leaves_complete_lines_and_resume_finishes(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "homog_cli.cli", "batch", str(SUITE / "manifest.csv"), "-o", str(out),
           "--workers", "2", "--no-escalate"]
    # A shell without job control starts background jobs with SIGINT ignored, and children inherit
    # that: give the batch the default disposition, as a terminal would.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    results = out / RESULTS_NAME
    deadline = time.time() + 240
    while time.time() < deadline and not (results.exists() and results.read_text().count("\n") >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    recs = _lines(out)  # every line parses: none is torn
    n = len(read_manifest(SUITE / "manifest.csv"))
    assert 2 <= len(recs) < n
    res = CliRunner().invoke(main, ["batch", str(SUITE / "manifest.csv"), "-o", str(out), "--resume",
                                    "--no-escalate"])
    assert res.exit_code == 0, res.output
    ids = [r["id"] for r in _lines(out)]
    assert len(ids) == n and len(set(ids)) == n


def _disk_fills_after_one_line(monkeypatch):
    """The second fsync of the results file fails as a full disk would (ENOSPC); other files (the
    batch's batch.json) are written before it."""
    calls = {"n": 0}
    real_fsync = os.fsync

    def fsync(fd):
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if name.endswith("results.ndjson"):
            calls["n"] += 1
            if calls["n"] >= 2:
                raise OSError(28, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_disk_full_is_a_clear_error_and_corrupts_nothing(tmp_path, monkeypatch):
    rows = read_manifest(SUITE / "manifest.csv")[:3]
    _disk_fills_after_one_line(monkeypatch)
    with pytest.raises(HomogError, match="No space left"):
        run_batch(rows, FAST, tmp_path / "out")
    monkeypatch.undo()
    recs = _lines(tmp_path / "out")  # what is there parses
    assert recs and recs[0]["id"] == rows[0]["id"]


def test_unwritable_results_file_is_exit_2(tmp_path):
    out = tmp_path / "out"
    (out / RESULTS_NAME).mkdir(parents=True)  # a folder where the results file should be
    res = CliRunner().invoke(main, ["batch", str(SUITE / "manifest.csv"), "-o", str(out), "--no-escalate"])
    assert res.exit_code == 2 and "results file" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


VARYING = {"timings", "seconds", "ms"}


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VARYING}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


@pytest.mark.slow
def test_same_command_twice_gives_the_same_json_apart_from_timings(tmp_path):
    row = read_manifest(SUITE / "manifest.csv")[3]
    outs = []
    for k in range(2):
        res = CliRunner().invoke(main, ["estimate", str(row["a"]), str(row["b"]), "--json"])
        assert res.exit_code == 0, res.output
        outs.append(_strip(json.loads(res.stdout)))
    assert outs[0] == outs[1]
    for k in range(2):
        run_batch([row], FAST, tmp_path / f"b{k}")
    assert _strip(_lines(tmp_path / "b0")) == _strip(_lines(tmp_path / "b1"))


@pytest.mark.slow
def test_cli_batch_with_a_dying_worker_finishes_and_exits_1_naming_it(tmp_path, monkeypatch):
    rows = read_manifest(SUITE / "manifest.csv")[:4]
    manifest = tmp_path / "m.csv"
    manifest.write_text("id,a,b\n" + "".join(f"{r['id']},{r['a']},{r['b']}\n" for r in rows))
    monkeypatch.setenv("HOMOG_FAULT_CRASH_ID", rows[1]["id"])
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["batch", str(manifest), "-o", str(out), "--workers", "2", "--no-escalate"])
    assert res.exit_code == 1, res.output
    assert rows[1]["id"] in res.stderr
    recs = {r["id"]: r for r in _lines(out)}
    assert len(recs) == 4 and "died" in recs[rows[1]["id"]]["error"]


def test_cli_disk_full_is_exit_1_in_one_line(tmp_path, monkeypatch):
    _disk_fills_after_one_line(monkeypatch)
    res = CliRunner().invoke(main, ["batch", str(SUITE / "manifest.csv"), "-o", str(tmp_path / "out"),
                                    "--no-escalate", "-q"])
    monkeypatch.undo()
    assert res.exit_code == 1, res.output
    assert len(res.stderr.strip().splitlines()) == 1 and "No space left" in res.stderr
    assert _lines(tmp_path / "out")  # the lines written before are complete
