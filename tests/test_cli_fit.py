import json

import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.geometry import apply_homography, corner_error
from homog_cli.io import format_matches

from conftest import random_homography


@pytest.fixture
def matches(tmp_path, rng):
    H = random_homography(rng)
    src = rng.uniform(0, 640, (200, 2))
    dst = apply_homography(H, src) + rng.normal(0, 0.3, (200, 2))
    dst[:60] = rng.uniform(0, 640, (60, 2))
    path = tmp_path / "m.csv"
    path.write_text(format_matches(src, dst, scores=rng.uniform(0, 1, 200)))
    return H, src, dst, path


def _one_line_error(res, code, needle):
    assert res.exit_code == code, (res.exit_code, res.output)
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], res.stderr
    assert "Traceback" not in res.stderr


def test_fit_json_stdout_is_pure_json(matches):
    H, _, _, path = matches
    res = CliRunner().invoke(main, ["fit", str(path), "--json", "--seed", "4"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert corner_error(np.array(d["H"]), H, 640, 480) < 0.25  # measured 0.077
    assert d["n_points"] == 200 and d["n_inliers"] >= 135 and d["seed"] == 4
    assert d["config"]["robust"]["threshold"] == 3.0


def test_fit_output_file_tsv_npy_and_stdin(matches, tmp_path):
    H, src, dst, path = matches
    out = tmp_path / "r.json"
    res = CliRunner().invoke(main, ["fit", str(path), "-o", str(out), "--threshold", "2"])
    assert res.exit_code == 0 and "inliers:" in res.stdout
    d = json.loads(out.read_text())
    assert d["config"]["robust"]["threshold"] == 2.0
    tsv = tmp_path / "m.tsv"
    tsv.write_text(path.read_text().replace(",", "\t"))
    npy = tmp_path / "m.npy"
    np.save(npy, np.c_[src, dst])
    for arg, inp in ((str(tsv), None), (str(npy), None), ("-", path.read_text())):
        res = CliRunner().invoke(main, ["fit", arg, "--json"], input=inp)
        assert res.exit_code == 0, res.output
        assert corner_error(np.array(json.loads(res.stdout)["H"]), H, 640, 480) < 0.25  # measured 0.077


def test_fit_same_seed_same_json_apart_from_timings(matches):
    path = matches[3]
    outs = []
    for _ in range(2):
        d = json.loads(CliRunner().invoke(main, ["fit", str(path), "--json"]).stdout)
        d.pop("timings")
        outs.append(d)
    assert outs[0] == outs[1]


def test_fit_config_file_and_flag_precedence(matches, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[robust]\nthreshold = 5.0\nmax_iters = 500\n")
    res = CliRunner().invoke(main, ["fit", str(matches[3]), "--json", "--config", str(cfg), "--max-iters", "300"])
    d = json.loads(res.stdout)["config"]["robust"]
    assert d["threshold"] == 5.0 and d["max_iters"] == 300
    bad = tmp_path / "bad.toml"
    bad.write_text("[robust]\nthreshhold = 5.0\n")
    _one_line_error(CliRunner().invoke(main, ["fit", str(matches[3]), "--config", str(bad)]), 2, "threshhold")


def test_fit_bad_input(tmp_path, matches):
    r = CliRunner()
    for name, text, needle in (
        ("nan", "x_a,y_a,x_b,y_b\n1,2,3,4\n1,nan,3,4\n5,6,inf,8\n", "lines 3, 4"),
        ("header", "a,b,c,d\n1,2,3,4\n", "header"),
        ("ragged", "x_a,y_a,x_b,y_b\n1,2,3\n", ":2:"),
    ):
        path = tmp_path / f"{name}.csv"
        path.write_text(text)
        _one_line_error(r.invoke(main, ["fit", str(path)]), 2, needle)
    _one_line_error(r.invoke(main, ["fit", str(tmp_path / "missing.csv")]), 2, "no such")
    _one_line_error(r.invoke(main, ["fit", str(matches[3]), "--threshold", "0"]), 2, "threshold")
    _one_line_error(r.invoke(main, ["fit", str(matches[3]), "--confidence", "1.5"]), 2, "confidence")
    _one_line_error(r.invoke(main, ["fit", str(matches[3]), "-o", str(tmp_path / "no" / "r.json")]), 2,
                    "does not exist")


def test_fit_estimation_failure_is_exit_1(tmp_path):
    line = tmp_path / "line.csv"
    line.write_text("x_a,y_a,x_b,y_b\n" + "".join(f"{i},{2 * i},{i + 1},{2 * i + 1}\n" for i in range(10)))
    out = tmp_path / "r.json"
    res = CliRunner().invoke(main, ["fit", str(line), "-o", str(out)])
    _one_line_error(res, 1, "collinear")
    assert not out.exists()
    # Two matches: an estimate that cannot be made (exit 1), not unreadable input.
    short = tmp_path / "short.csv"
    short.write_text("x_a,y_a,x_b,y_b\n1,2,3,4\n5,6,7,8\n")
    _one_line_error(CliRunner().invoke(main, ["fit", str(short), "-o", str(out)]), 1, "too few correspondences: 2")
    assert not out.exists()


def test_fit_debug_shows_traceback(tmp_path):
    line = tmp_path / "line.csv"
    line.write_text("x_a,y_a,x_b,y_b\n" + "".join(f"{i},{2 * i},{i + 1},{2 * i + 1}\n" for i in range(10)))
    from homog_cli.errors import EstimationError

    res = CliRunner().invoke(main, ["--debug", "fit", str(line)])
    assert isinstance(res.exception, EstimationError), repr(res.exception)
    res = CliRunner().invoke(main, ["fit", str(line), "--debug"])
    assert isinstance(res.exception, EstimationError), repr(res.exception)
