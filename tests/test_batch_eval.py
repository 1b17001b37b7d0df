import csv
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.batch import RESULTS_NAME, run_batch, sanitise_id
from homog_cli.cli import main
from homog_cli.config import Config, PipelineConfig
from homog_cli.io import read_manifest
from homog_cli.errors import InvalidInputError

from conftest import SUITE

FAST = Config(pipeline=PipelineConfig(escalate=False))


def _rows(n=4):
    return read_manifest(SUITE / "manifest.csv")[:n]


def _records(folder):
    lines = (Path(folder) / RESULTS_NAME).read_text().splitlines()
    return [json.loads(line) for line in lines]


@pytest.mark.slow
def test_batch_writes_one_line_per_pair_and_resumes_without_loss_or_duplicates(tmp_path):
    rows = _rows(4)
    out = tmp_path / "out"
    s = run_batch(rows, FAST, out)
    assert s.done == 4 and s.failed == 0
    recs = _records(out)
    assert sorted(r["id"] for r in recs) == sorted(r["id"] for r in rows)
    # An interrupted run: two complete lines and a torn third one.
    text = (out / RESULTS_NAME).read_text().splitlines()
    (out / RESULTS_NAME).write_text(text[0] + "\n" + text[1] + "\n" + text[2][: len(text[2]) // 2])
    kept = {json.loads(text[0])["id"]: json.loads(text[0]), json.loads(text[1])["id"]: json.loads(text[1])}
    s = run_batch(rows, FAST, out, resume=True)
    assert s.skipped == 2 and s.done == 2
    recs = _records(out)
    ids = [r["id"] for r in recs]
    assert sorted(ids) == sorted(r["id"] for r in rows) and len(ids) == len(set(ids))
    for r in recs:
        if r["id"] in kept:
            assert r == kept[r["id"]]  # not rerun
    # A changed config changes the key: everything runs again, still once per id.
    other = Config(pipeline=PipelineConfig(escalate=False), robust=FAST.robust.__class__(threshold=2.0))
    s = run_batch(rows, other, out, resume=True)
    assert s.skipped == 0 and len(_records(out)) == 4


def test_failing_pairs_are_recorded_and_the_batch_goes_on(tmp_path):
    good = _rows(1)[0]
    (tmp_path / "bad.png").write_bytes(b"not an image")
    rows = [good, {"id": "corrupt", "a": tmp_path / "bad.png", "b": good["b"], "truth": None},
            {"id": "noise", "a": tmp_path / "bad.png", "b": tmp_path / "bad.png", "truth": None}]
    s = run_batch(rows, FAST, tmp_path / "out")
    assert s.done == 3 and s.failed == 2
    recs = {r["id"]: r for r in _records(tmp_path / "out")}
    assert recs[good["id"]]["status"] == "ok"
    assert "not an image" in recs["corrupt"]["error"]
    # Grouped by reason (the path named in each message left out); a retry cannot change them.
    assert list(s.failure_groups.values()) == [["corrupt", "noise"]] and s.retryable_ids == []


def test_missing_images_are_named_before_anything_runs(tmp_path):
    good = _rows(1)[0]
    rows = [good, {"id": "missing", "a": tmp_path / "nope.png", "b": good["b"], "truth": None},
            {"id": "gone", "a": good["a"], "b": tmp_path / "gone.png", "truth": None}]
    with pytest.raises(InvalidInputError, match=r"2 image path\(s\) are not files: missing: .*nope.png; gone: .*gone.png"):
        run_batch(rows, FAST, tmp_path / "out")
    assert not (tmp_path / "out" / "results.ndjson").exists()


@pytest.mark.slow
def test_hostile_ids_stay_inside_outdir(tmp_path):
    base = _rows(1)[0]
    ids = ["../../escape", "/etc/passwd", "a/b/c", "..", ".hidden", "ok-id"]
    manifest = tmp_path / "m.csv"
    with manifest.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b"])
        for i in ids:
            w.writerow([i, str(base["a"]), str(base["b"])])
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["batch", str(manifest), "-o", str(out), "--save-overlays", "--no-escalate"])
    assert res.exit_code == 0, res.output
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix == ".png"]
    assert len(written) == len(ids)
    for p in written:
        assert p.parent == out / "overlays" and not p.name.startswith(".")
    assert len({sanitise_id(i) for i in ids}) == len(ids)


@pytest.mark.slow
def test_same_h_whatever_the_executor(tmp_path):
    rows = _rows(4)
    run_batch(rows, FAST, tmp_path / "w1", workers=1)
    run_batch(rows, FAST, tmp_path / "w2", workers=2)
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        run_batch(rows, FAST, tmp_path / "dask", scheduler=cluster.scheduler_address)
    runs = [{r["id"]: r["H"] for r in _records(tmp_path / d)} for d in ("w1", "w2", "dask")]
    assert runs[0] == runs[1] == runs[2]  # bit-identical H, any executor


def _perturbed_suite(tmp_path, rows, which):
    out = tmp_path / "suite"
    out.mkdir()
    lines = ["id,a,b,truth"]
    for r in rows:
        truth = json.loads(Path(r["truth"]).read_text())
        if r["id"] in which:
            H = np.asarray(truth["H"])
            truth["H"] = (np.array([[1, 0, 6.0], [0, 1, 0], [0, 0, 1]]) @ H).tolist()  # 6 px shift
        (out / f"{r['id']}.json").write_text(json.dumps(truth))
        lines.append(f"{r['id']},{r['a']},{r['b']},{r['id']}.json")
    (out / "manifest.csv").write_text("\n".join(lines) + "\n")
    return out / "manifest.csv"


@pytest.mark.slow
def test_eval_baseline_regression_names_the_pairs_and_junit_parses(tmp_path):
    rows = _rows(4)
    run_batch(rows, FAST, tmp_path / "res")
    results = tmp_path / "res" / RESULTS_NAME
    base = tmp_path / "baseline.json"
    r = CliRunner()
    res = r.invoke(main, ["eval", str(SUITE / "manifest.csv"), "--results", str(results), "--save-baseline",
                          str(base), "--json"])
    # Pairs beyond the first four have no result: they count as failures, not as a crash.
    assert res.exit_code == 0, res.output
    manifest = _perturbed_suite(tmp_path, rows, {rows[1]["id"], rows[3]["id"]})
    junit = tmp_path / "j.xml"
    res = r.invoke(main, ["eval", str(manifest), "--results", str(results), "--baseline", str(base),
                          "--junit", str(junit), "--markdown", str(tmp_path / "t.md"), "--plot", str(tmp_path / "p.png")])
    assert res.exit_code == 1, res.output
    assert rows[1]["id"] in res.stderr and rows[3]["id"] in res.stderr
    assert rows[0]["id"] not in res.stderr
    suite = ET.parse(junit).getroot()
    assert suite.tag == "testsuite" and int(suite.get("tests")) == 4 and int(suite.get("failures")) == 2
    failed = {c.get("name") for c in suite if c.find("failure") is not None}
    assert failed == {rows[1]["id"], rows[3]["id"]}
    assert (tmp_path / "t.md").read_text().startswith("| estimator")
    assert (tmp_path / "p.png").stat().st_size > 0


@pytest.mark.slow
def test_eval_runs_estimators_side_by_side(tmp_path):
    rows = _rows(2)
    manifest = tmp_path / "m.csv"
    manifest.write_text("id,a,b,truth\n" + "".join(f"{r['id']},{r['a']},{r['b']},{r['truth']}\n" for r in rows))
    res = CliRunner().invoke(main, ["eval", str(manifest), "--estimators", "homog,opencv-magsac", "--json",
                                    "--no-escalate"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    # The pipeline as its own row, then each estimator without the tracked refit that would
    # replace its answer (issue 28: with it, the rows differed by noise only).
    assert d["estimators"] == ["pipeline", "homog (no refit)", "opencv-magsac (no refit)"]
    assert d["summary"]["pipeline"]["success"]["3px"] == 1.0
    assert d["summary"]["homog (no refit)"]["success"]["3px"] == 1.0
    # Without the refit the estimator's own answer is scored: not the pipeline's tracked one
    # (easy pairs, measured: the pipeline 0.009 px, homog alone 0.041, MAGSAC++ alone 0.097).
    errors = {k: [p["error"] for p in v] for k, v in d["pairs"].items()}
    assert errors["pipeline"] != errors["homog (no refit)"]
    assert errors["homog (no refit)"] != errors["opencv-magsac (no refit)"]
    bad = CliRunner().invoke(main, ["eval", str(manifest), "--estimators", "homog,nope"])
    assert bad.exit_code == 2 and "nope" in bad.stderr


def test_auc():
    from homog_cli.evaluation import auc

    assert auc(np.array([0.0, 0.0]), 3) == 1.0
    assert auc(np.array([np.inf, np.inf]), 3) == 0.0
    assert auc(np.array([1.5]), 3) == pytest.approx(0.5)
