"""Every JSON and NDJSON output validates against the JSON Schema shipped in the package."""

import json
from importlib import resources

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extras: pip install -e '.[test]'")

from homog_cli.batch import RESULTS_NAME  # noqa: E402
from homog_cli.cli import main  # noqa: E402
from homog_cli.synthetic import render_strip  # noqa: E402

from conftest import SUITE, two_views_and_a_stranger  # noqa: E402


def _validate(obj, name):
    schema = json.loads((resources.files("homog_cli") / "schemas" / name).read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(obj, schema, cls=jsonschema.Draft202012Validator)
    from homog_cli import SCHEMA_VERSION

    assert obj["schema_version"] == SCHEMA_VERSION == 2


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("schemas")
    import csv

    with open(SUITE / "manifest.csv", newline="") as fh:
        row = next(csv.DictReader(fh))
    flat = d / "flat.png"
    cv2.imwrite(str(flat), np.full((200, 260), 80, np.uint8))
    return str(SUITE / row["a"]), str(SUITE / row["b"]), str(flat), d


def test_estimate_json_ok_and_failed(pair):
    a, b, flat, d = pair
    res = CliRunner().invoke(main, ["estimate", a, b, "--json", "--no-escalate"])
    assert res.exit_code == 0
    _validate(json.loads(res.stdout), "estimate.schema.json")
    other = render_strip(1, "easy", rng=7, texture="coins").images[0]
    cv2.imwrite(str(d / "other.png"), other)
    res = CliRunner().invoke(main, ["estimate", a, str(d / "other.png"), "--json", "--no-escalate"])
    assert res.exit_code == 1
    failed = json.loads(res.stdout)
    assert failed["H"] is None
    _validate(failed, "estimate.schema.json")
    # The schema has teeth: a failed result dressed with an H, or an unknown verdict, does not validate.
    with pytest.raises(jsonschema.ValidationError):
        _validate(dict(failed, H=np.eye(3).tolist()), "estimate.schema.json")
    with pytest.raises(jsonschema.ValidationError):
        _validate(dict(failed, verdict="fine"), "estimate.schema.json")


def test_fit_json(pair, tmp_path):
    a, b, _, _ = pair
    m = tmp_path / "m.csv"
    assert CliRunner().invoke(main, ["match", a, b, "-o", str(m)]).exit_code == 0
    res = CliRunner().invoke(main, ["fit", str(m), "--json"])
    assert res.exit_code == 0
    _validate(json.loads(res.stdout), "fit.schema.json")


def test_stitch_reports_ok_and_failed(tmp_path):
    paths = two_views_and_a_stranger(tmp_path)
    res = CliRunner().invoke(main, ["stitch", *paths[:2], "-o", str(tmp_path / "p.png"), "--json", "--no-escalate"])
    assert res.exit_code == 0
    _validate(json.loads(res.stdout), "stitch.schema.json")
    res = CliRunner().invoke(main, ["stitch", *paths, "-o", str(tmp_path / "q.png"), "--json", "--no-escalate"])
    assert res.exit_code == 1
    _validate(json.loads(res.stdout), "stitch.schema.json")


def test_batch_records_and_eval(pair, tmp_path):
    a, b, flat, _ = pair
    manifest = tmp_path / "m.csv"
    truth = SUITE / "easy-0000" / "truth.json"
    manifest.write_text(f"id,a,b,truth\ngood,{a},{b},{truth}\nbad,{flat},{flat},{truth}\n")
    out = tmp_path / "out"
    assert CliRunner().invoke(main, ["batch", str(manifest), "-o", str(out), "--no-escalate"]).exit_code == 1
    recs = [json.loads(line) for line in (out / RESULTS_NAME).read_text().splitlines()]
    assert {r["status"] for r in recs} == {"ok", "failed"}
    for rec in recs:
        _validate(rec, "batch-record.schema.json")
    res = CliRunner().invoke(main, ["eval", str(manifest), "--results", str(out / RESULTS_NAME), "--json"])
    assert res.exit_code == 0, res.output
    _validate(json.loads(res.stdout), "eval.schema.json")
