import hashlib
import pytest
import json

import numpy as np
from click.testing import CliRunner

from homog_cli.cli import main


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.mark.slow
def test_synth_writes_pairs_and_manifest(tmp_path):
    out = tmp_path / "suite"
    res = CliRunner().invoke(main, ["synth", "-o", str(out), "--count", "3", "--preset", "easy,hard", "--seed", "5"])
    assert res.exit_code == 0, res.output
    lines = (out / "manifest.csv").read_text().splitlines()
    assert lines[0] == "id,a,b,truth"
    assert [l.split(",")[0] for l in lines[1:]] == ["easy-0000", "hard-0001", "easy-0002"]
    truth = json.loads((out / "hard-0001" / "truth.json").read_text())
    assert np.asarray(truth["H"]).shape == (3, 3) and truth["seed"] == 5 and truth["preset"] == "hard"
    import cv2

    img = cv2.imread(str(out / "easy-0000" / "a.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640, 3)
    # Same seed, same bytes.
    out2 = tmp_path / "again"
    CliRunner().invoke(main, ["synth", "-o", str(out2), "--count", "3", "--preset", "easy,hard", "--seed", "5"])
    assert _digest(out) == _digest(out2)


def _one_line_error(res, code, needle):
    assert res.exit_code == code, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], res.stderr
    assert "Traceback" not in res.output


def test_synth_bad_input(tmp_path):
    r = CliRunner()
    _one_line_error(r.invoke(main, ["synth", "-o", str(tmp_path / "x"), "--preset", "nope"]), 2, "unknown preset")
    _one_line_error(r.invoke(main, ["synth", "-o", str(tmp_path / "x"), "--count", "0"]), 2, "--count")
    f = tmp_path / "file.txt"
    f.write_text("x")
    _one_line_error(r.invoke(main, ["synth", "-o", str(f)]), 2, "not a folder")
    _one_line_error(r.invoke(main, ["synth", "-o", str(f / "sub")]), 2, "cannot create")
    # /proc refuses new folders even to root: an unwritable output location.
    _one_line_error(r.invoke(main, ["synth", "-o", "/proc/homog-test-out"]), 2, "cannot create")
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())
