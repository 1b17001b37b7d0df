"""Scripts, pipes and batches (issue 28): homog chained the way shell scripts chain it, through
real pipes between real processes: ``-`` for every input, readers that close early, ``-q``, sinks,
failed results fed on, unrelated images, records that know what made them.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import SUITE

PAIR = SUITE / "easy-0000"
HOMOG = [sys.executable, "-m", "homog_cli.cli"]


def run(*args, stdin=None, input=None, cwd=None, timeout=240):
    """``homog ARGS``: ``(exit code, stdout bytes, stderr text)``."""
    r = subprocess.run([*HOMOG, *map(str, args)], stdin=stdin, input=input, capture_output=True, cwd=cwd,
                       timeout=timeout)
    return r.returncode, r.stdout, r.stderr.decode()


def pipe(first: list, second: list, cwd=None, timeout=240):
    """``homog FIRST | homog SECOND`` through an OS pipe; both exit codes, the second's output."""
    p1 = subprocess.Popen([*HOMOG, *map(str, first)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd)
    p2 = subprocess.Popen([*HOMOG, *map(str, second)], stdin=p1.stdout, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, cwd=cwd)
    p1.stdout.close()  # the second process holds the only read end, as a shell pipe does
    out2, err2 = p2.communicate(timeout=timeout)
    err1 = p1.stderr.read().decode()
    p1.stderr.close()
    return p1.wait(timeout=timeout), p2.returncode, out2, err1 + err2.decode()


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipes")
    for name in ("a.png", "b.png"):
        shutil.copy(PAIR / name, d / name)
    # Two images of different scenes: nothing in common.
    other = sorted(p for p in SUITE.iterdir() if p.is_dir() and p.name.startswith("medium"))[0]
    shutil.copy(other / "a.png", d / "other.png")
    rng = np.random.default_rng(5)
    cv2.imwrite(str(d / "noise.png"), rng.integers(0, 255, (480, 640), dtype=np.uint8))
    return d


def _H(d: Path) -> np.ndarray:
    return np.array(json.loads((PAIR / "truth.json").read_text())["H"])


# ----------------------------------------------------------------------------- pipes
@pytest.mark.slow
def test_estimate_into_warp_through_a_pipe(work, tmp_path):
    out = tmp_path / "w.png"
    c1, c2, _, err = pipe(["estimate", work / "a.png", work / "b.png", "-o", "-"],
                          ["warp", work / "a.png", "--H", "-", "--ref", work / "b.png", "-o", out])
    assert (c1, c2) == (0, 0), err
    warped = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert warped.shape[:2] == cv2.imread(str(work / "b.png")).shape[:2]
    # The same through a 3x3 text file and through the pipe: the same pixels.
    code, _, err = run("estimate", work / "a.png", work / "b.png", "-o", tmp_path / "H.txt")
    assert code == 0, err
    code, _, err = run("warp", work / "a.png", "--H", tmp_path / "H.txt", "--ref", work / "b.png", "-o",
                       tmp_path / "w2.png")
    assert code == 0, err
    assert np.array_equal(warped, cv2.imread(str(tmp_path / "w2.png"), cv2.IMREAD_UNCHANGED))


def test_match_into_fit_through_a_pipe(work):
    c1, c2, out, err = pipe(["match", work / "a.png", work / "b.png", "-o", "-"], ["fit", "-", "--json"])
    assert (c1, c2) == (0, 0), err
    d = json.loads(out)
    assert d["verdict"] == "ok" and d["n_inliers"] > 100  # measured: 1000+ of the easy pair's matches


@pytest.mark.slow
def test_dash_is_standard_input_for_every_input(work, tmp_path):
    # Images
    with open(work / "a.png", "rb") as fh:
        code, out, err = run("estimate", "-", work / "b.png", "--json", "--no-escalate", stdin=fh)
    assert code == 0, err
    via_stdin = json.loads(out)["H"]
    code, out, err = run("estimate", work / "a.png", work / "b.png", "--json", "--no-escalate")
    assert code == 0 and np.allclose(json.loads(out)["H"], via_stdin, rtol=0, atol=1e-9)
    # An H as 3x3 text on stdin
    text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in _H(work)).encode()
    code, _, err = run("warp", work / "a.png", "--H", "-", "--size", "64x48", "-o", tmp_path / "s.png", input=text)
    assert code == 0, err
    # A manifest on stdin: paths relative to the current folder
    manifest = b"id,a,b\np1,a.png,b.png\n"
    code, _, err = run("batch", "-", "-o", tmp_path / "out", "--no-escalate", input=manifest, cwd=work)
    assert code == 0, err
    rec = json.loads((tmp_path / "out" / "results.ndjson").read_text())
    # The record's path resolves from OUTDIR (issue 35.7), to the file the manifest named.
    assert rec["status"] == "ok" and (tmp_path / "out" / rec["a"]).resolve() == (work / "a.png").resolve()
    # Standard input feeds one input at most
    code, _, err = run("warp", "-", "--H", "-", "-o", tmp_path / "x.png", input=b"")
    assert code == 2 and "standard input (-) can feed one input only" in err


@pytest.mark.parametrize("args", [
    ["estimate", "{d}/a.png", "{d}/b.png", "--json", "--no-escalate"],
    ["match", "{d}/a.png", "{d}/b.png", "-o", "-"],
    ["warp", "{d}/a.png", "--H", "{H}", "-o", "-"],
    ["eval", "{m}", "--no-escalate"],
])
@pytest.mark.slow
def test_a_reader_that_closes_early_ends_homog_quietly(work, tmp_path, args):
    # `homog ... | head -c 0`, `homog eval ... | true`: the reader is gone before homog writes.
    np.savetxt(tmp_path / "H.txt", _H(work))
    (tmp_path / "m.csv").write_text(f"id,a,b,truth\np,{PAIR / 'a.png'},{PAIR / 'b.png'},{PAIR / 'truth.json'}\n")
    argv = [a.format(d=work, H=tmp_path / "H.txt", m=tmp_path / "m.csv") for a in args]
    p = subprocess.Popen([*HOMOG, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=240) == 0, err  # exit 0, as `head` users expect (README: Conventions)
    assert "Traceback" not in err and "error" not in err, err


# ----------------------------------------------------------------------------- quiet and sinks
@pytest.mark.slow
def test_quiet_silences_the_summary(work, tmp_path):
    code, out, err = run("estimate", work / "a.png", work / "b.png", "-o", tmp_path / "H.txt", "-q")
    assert code == 0 and out == b"", out
    assert tmp_path.joinpath("H.txt").read_text().count("\n") == 3
    # Without -o, stdout is the only place the result goes: -q prints the H alone.
    code, out, _ = run("-q", "estimate", work / "a.png", work / "b.png", "--no-escalate")
    assert code == 0 and out.decode().startswith("H = [[") and "verdict" not in out.decode()
    code, out, _ = run("warp", work / "a.png", "--H", tmp_path / "H.txt", "-o", tmp_path / "w.png", "-q")
    assert code == 0 and out == b""


@pytest.mark.slow
def test_dev_null_is_a_sink_for_every_output(work, tmp_path):
    np.savetxt(tmp_path / "H.txt", _H(work))
    for args in (["estimate", work / "a.png", work / "b.png", "-o", os.devnull, "--no-escalate"],
                 ["warp", work / "a.png", "--H", tmp_path / "H.txt", "-o", os.devnull],
                 ["match", work / "a.png", work / "b.png", "-o", os.devnull],
                 ["estimate", work / "a.png", work / "b.png", "--overlay", os.devnull, "--no-escalate"]):
        code, _, err = run(*args)
        assert code == 0, (args, err)
    assert os.path.exists(os.devnull) and not Path(os.devnull).is_file()  # still the device


@pytest.mark.slow
def test_a_failed_result_given_as_h_says_it_failed(work, tmp_path):
    code, _, err = run("estimate", work / "a.png", work / "other.png", "-o", tmp_path / "failed.json")
    assert code == 1, err
    assert json.loads((tmp_path / "failed.json").read_text())["H"] is None
    code, _, err = run("warp", work / "a.png", "--H", tmp_path / "failed.json", "-o", tmp_path / "w.png")
    assert code == 2 and "this estimate failed (verdict failed" in err and "shape" not in err, err
    assert not (tmp_path / "w.png").exists()


def test_presets_are_found_by_name_from_any_folder(work, tmp_path):
    code, out, err = run("estimate", work / "a.png", work / "b.png", "--config", "fast", "--json", cwd=tmp_path)
    assert code == 0, err
    assert json.loads(out)["config"]["pipeline"]["escalate"] is False  # fast.toml turns escalation off
    code, out, _ = run("--help")
    assert b"default, fast, accurate" in out


# ----------------------------------------------------------------------------- unrelated images
def test_unrelated_images_are_refused_after_the_escalations_first_step(work, tmp_path):
    code, out, err = run("estimate", work / "a.png", work / "other.png", "--json")
    assert code == 1
    lines = [x for x in err.splitlines() if x.startswith("homog: error:")]
    assert len(lines) == 1 and "no overlap found between" in lines[0] and "other.png" in lines[0], err
    assert "ASIFT at 320 px" in lines[0] and "n_features_a=" not in lines[0], lines[0]  # its counts said once
    d = json.loads(out)
    assert d["H"] is None and d["escalated"] is True and d["quality"]["overlap"]["found"] is False
    assert d["quality"]["overlap"]["escalation"]["views"] == [320, 2]  # the cheapest step, and no other
    assert not [a for a in d["attempts"] if a["effective"].get("features", {}).get("asift_views", [320])[0] > 320]
    assert d["reasons"] == [d["reasons"][0]] and d["reasons"][0].startswith("no overlap found")
    # One reason for one cause, whatever the preset: without escalation too.
    code, out, err = run("estimate", work / "a.png", work / "other.png", "--config", "fast", "--json")
    assert code == 1 and json.loads(out)["reasons"][0].startswith("no overlap found"), out
    assert "escalation is off" in err, err


@pytest.mark.slow
def test_stitch_names_every_unconnected_image_and_partial_needs_two(work, tmp_path):
    for extra in ([], ["--partial"]):
        code, _, err = run("stitch", work / "a.png", work / "other.png", "-o", tmp_path / "p.png", *extra)
        assert code == 1, err
        assert "2 of 2 images connect to no other" in err and "nothing to stitch" in err, err
        assert not (tmp_path / "p.png").exists()


def test_the_api_matches_the_cli(work):
    from homog_cli.mosaic import stitch_images
    from homog_cli.pipeline import align_pair

    a = cv2.imread(str(work / "a.png"))
    pair = align_pair(a, cv2.imread(str(work / "other.png")), rng=0)
    assert pair.verdict == "failed" and pair.H is None and pair.robust.H is not None
    assert pair.failure("a", "o").startswith("no overlap found between a and o")
    res = stitch_images([work / "a.png", str(work / "b.png")])
    assert res.used == (0, 1) and res.pano.ndim == 3


# ----------------------------------------------------------------------------- batches
@pytest.mark.slow
def test_batch_records_know_what_made_them_and_resume_says_what_it_reruns(work, tmp_path):
    m = tmp_path / "m.csv"
    m.write_text(f"id,a,b\np1,{work / 'a.png'},{work / 'b.png'}\np2,{work / 'b.png'},{work / 'a.png'}\n")
    out = tmp_path / "out"
    code, _, err = run("batch", m, "-o", out, "--no-escalate")
    assert code == 0, err
    recs = [json.loads(x) for x in (out / "results.ndjson").read_text().splitlines()]
    from homog_cli.io import code_version, file_digest

    for r in recs:
        assert r["version"] == code_version() and "+" in r["version"] and len(r["config_digest"]) == 16
        a = out / r["a"]  # recorded relative to OUTDIR
        assert r["inputs"]["a"] == {"size": a.stat().st_size, "sha256": file_digest(a)}
    # A record made by other code (an upgrade) is rerun, and the resume says so.
    recs[0].update(version="0.1.0", key="made-by-0.1.0")
    (out / "results.ndjson").write_text("".join(json.dumps(r) + "\n" for r in recs))
    code, out_, err = run("batch", m, "-o", out, "--no-escalate", "--resume")
    assert code == 0, err
    assert "resume: rerunning 1 pair(s) recorded by other code (1)" in err and b"(1 run now, 1 recorded before)" in out_
    # Another config: every pair rerun, said.
    code, _, err = run("batch", m, "-o", out, "--no-escalate", "--resume", "--threshold", "2.5")
    assert code == 0 and "rerunning 2 pair(s) recorded by another config (2)" in err, err


@pytest.mark.slow
def test_eval_refuses_records_of_other_images(work, tmp_path):
    m = tmp_path / "m.csv"
    m.write_text(f"id,a,b,truth\np1,{work / 'a.png'},{work / 'b.png'},{PAIR / 'truth.json'}\n")
    out = tmp_path / "out"
    assert run("batch", m, "-o", out, "--no-escalate")[0] == 0
    # The same id in another suite, of other images.
    other = tmp_path / "other.csv"
    other.write_text(f"id,a,b,truth\np1,{work / 'b.png'},{work / 'a.png'},{PAIR / 'truth.json'}\n")
    code, _, err = run("eval", other, "--results", out / "results.ndjson")
    assert code == 2 and "made from other images" in err and "p1" in err, err
    code, _, err = run("eval", m, "--results", out / "results.ndjson")
    assert code == 0, err


@pytest.mark.slow
def test_batch_names_missing_files_before_running_and_groups_failures(work, tmp_path):
    m = tmp_path / "m.csv"
    # Paths relative to the current folder instead of the manifest's: every one named, nothing run.
    m.write_text("id,a,b\np1,a.png,b.png\np2,b.png,nope.png\n")
    code, _, err = run("batch", m, "-o", tmp_path / "out", cwd=work)
    assert code == 2 and "4 image path(s) are not files" in err and "relative to the manifest's folder" in err, err
    assert not (tmp_path / "out" / "results.ndjson").exists()
    ok = tmp_path / "ok.csv"
    ok.write_text(f"id,a,b\nu1,{work / 'a.png'},{work / 'noise.png'}\nu2,{work / 'noise.png'},{work / 'b.png'}\n"
                  f"g,{work / 'a.png'},{work / 'b.png'}\n")
    code, _, err = run("batch", ok, "-o", tmp_path / "out2", "-v")
    assert code == 1
    # Lines from the pool's workers reach stderr, naming their pair.
    assert "homog: pair u1: escalated" in err and "homog: pair u2: escalated" in err, err
    assert err.count("(no overlap)") >= 2, err
    assert "homog: 2 pair(s): no overlap found between a and b: u1, u2" in err, err
    assert "--retry-failed" not in err
