"""Users act on the verdict: estimate's stderr line, --fail-on suspect in estimate and batch, the
.txt warning, and eval's calibration section, per-pair table and JUnit properties.

photo-0025 of the committed suite (lens distortion and relief, corners that extrapolate far into
b's lens) is a suspect result with a bound of ~50 px; easy-0000 an ok one.
"""

from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ET

import pytest
from click.testing import CliRunner

from homog_cli.cli import main

from conftest import SUITE


def _pair(pid):
    return str(SUITE / pid / "a.png"), str(SUITE / pid / "b.png")


@pytest.fixture(scope="module")
def suspect_json():
    res = CliRunner().invoke(main, ["estimate", *_pair("photo-0025"), "--json"])
    return res


def test_estimate_suspect_writes_one_line_and_exits_0(suspect_json):
    res = suspect_json
    assert res.exit_code == 0
    d = json.loads(res.stdout)
    assert d["verdict"] == "suspect" and d["error_bound_px"] > 3.0  # measured 67 px (error 19.6 px)
    assert d["photometric"]["score"] > 0.35  # measured 0.79: the overlap agrees; the corners are the doubt
    lines = [line for line in res.stderr.splitlines() if "suspect:" in line]
    assert len(lines) == 1 and "error bound" in lines[0]


def test_fail_on_suspect_and_the_txt_warning(tmp_path):
    res = CliRunner().invoke(main, ["estimate", *_pair("photo-0025"), "-o", str(tmp_path / "H.txt"),
                                    "--fail-on", "suspect"])
    assert res.exit_code == 1
    assert "holds the matrix only" in res.stderr and "--fail-on suspect" in res.stderr
    assert (tmp_path / "H.txt").exists()  # the result is written whole; the exit code says what it is
    ok = CliRunner().invoke(main, ["estimate", *_pair("easy-0000"), "--fail-on", "suspect"])
    assert ok.exit_code == 0 and "suspect" not in ok.stderr
    # --max-error moves the line: the same pair is ok with a bound allowed up to 100 px.
    res = CliRunner().invoke(main, ["estimate", *_pair("photo-0025"), "--max-error", "100", "--fail-on", "suspect",
                                    "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["verdict"] == "ok"


def test_batch_fail_on_suspect_names_the_pairs(tmp_path):
    manifest = tmp_path / "m.csv"
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b", "truth"])
        for pid in ("easy-0000", "photo-0025"):
            a, b = _pair(pid)
            w.writerow([pid, a, b, str(SUITE / pid / "truth.json")])
    res = CliRunner().invoke(main, ["batch", str(manifest), "-o", str(tmp_path / "out"), "--fail-on", "suspect"])
    assert res.exit_code == 1 and "photo-0025" in res.stderr and "easy-0000" not in res.stderr
    recs = [json.loads(line) for line in (tmp_path / "out" / "results.ndjson").read_text().splitlines()]
    assert {r["id"]: r["verdict"] for r in recs} == {"easy-0000": "ok", "photo-0025": "suspect"}
    assert all(r["error_bound_px"] is not None for r in recs)
    # Without the flag the suspect record is a result: exit 0.
    res = CliRunner().invoke(main, ["batch", str(manifest), "-o", str(tmp_path / "out"), "--resume"])
    assert res.exit_code == 0

    # eval scores those records: calibration, per-pair verdicts and bounds, JUnit properties.
    junit = tmp_path / "j.xml"
    res = CliRunner().invoke(main, ["eval", str(manifest), "--results", str(tmp_path / "out" / "results.ndjson"),
                                    "--per-pair", "--junit", str(junit)])
    assert res.exit_code == 0, res.output
    assert "bound covers" in res.stdout and "| suspect |" in res.stdout
    props = {case.get("name"): {p.get("name"): p.get("value") for p in case.iter("property")}
             for case in ET.parse(junit).getroot().iter("testcase")}
    assert props["photo-0025"]["verdict"] == "suspect" and float(props["photo-0025"]["error_bound_px"]) > 3
    assert props["easy-0000"]["verdict"] == "ok"
    res = CliRunner().invoke(main, ["eval", str(manifest), "--results", str(tmp_path / "out" / "results.ndjson"),
                                    "--json"])
    cal = json.loads(res.stdout)["calibration"]["homog"]
    assert cal["coverage"] == 1.0 and cal["verdicts"]["suspect"]["3-10"] + cal["verdicts"]["suspect"][">10"] == 1
