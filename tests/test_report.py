"""``homog report`` and ``eval --html`` (issue 26): the page and its pictures, bad input, and the
page driven in a real browser (headless Chromium through Playwright).

The browser tests need Debian's ``chromium`` and the ``playwright`` package (a test extra);
``.ci/run`` installs the browser, so they always run there. Where either is missing they are
skipped, saying which.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import SUITE
from homog_cli.batch import run_batch
from homog_cli.cli import main
from homog_cli.config import Config, PipelineConfig
from homog_cli.io import read_manifest

FAST = Config(pipeline=PipelineConfig(escalate=False))


@pytest.fixture(scope="module")
def batch_dir(tmp_path_factory):
    """A batch of four synthetic pairs, one failed pair (noise), one whose image is deleted after
    the batch, and a torn last line; with the manifest (truth for all but the noise pair)."""
    d = tmp_path_factory.mktemp("report")
    rows = read_manifest(SUITE / "manifest.csv")[:4]
    rng = np.random.default_rng(1)
    noise = d / "noise.png"
    cv2.imwrite(str(noise), rng.integers(0, 255, (240, 320), dtype=np.uint8))
    gone = d / "gone.png"
    shutil.copy(rows[0]["a"], gone)
    rows += [{"id": "noise", "a": noise, "b": rows[1]["b"], "truth": rows[1]["truth"]},
             {"id": "gone", "a": gone, "b": rows[0]["b"], "truth": rows[0]["truth"]}]
    out = d / "out"
    run_batch(rows, FAST, out)
    gone.unlink()
    with open(out / "results.ndjson", "a") as fh:
        fh.write('{"id": "torn", "sta')  # an interrupted write
    manifest = d / "m.csv"
    with open(manifest, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "a", "b", "truth"])
        for r in rows:
            w.writerow([r["id"], r["a"], r["b"], r["truth"]])
    return out, manifest


def _report(out, *args):
    res = CliRunner().invoke(main, ["report", str(out), *map(str, args)])
    return res


@pytest.mark.slow
def test_report_writes_a_page_with_a_picture_per_pair(batch_dir, tmp_path):
    out, manifest = batch_dir
    page = tmp_path / "r.html"
    res = _report(out, "-o", page, "--manifest", manifest)
    assert res.exit_code == 0, res.output
    text = page.read_text()
    rows = json.loads(re.search(r'<script type="application/json" id=data>(.*?)</script>', text, re.S).group(1))
    by_id = {r["id"]: r for r in rows}
    assert set(by_id) == {r["id"] for r in read_manifest(manifest)}
    # Worst first: the failed pair leads.
    assert rows[0]["id"] == "noise" and rows[0]["verdict"] == "failed" and rows[0]["kind"] == "inputs"
    # A missing image: a placeholder with the reason, never a broken picture.
    assert by_id["gone"]["thumb"] is None and "no such file" in by_id["gone"]["note"]
    # The torn line is said, not hidden.
    assert "1 line(s) of results.ndjson could not be read" in text
    for r in rows:
        if r["thumb"]:
            pic = cv2.imread(str(tmp_path / r["thumb"]))
            assert pic is not None and max(pic.shape[:2]) <= 256
            assert (tmp_path / r["thumb"]).stat().st_size <= 30_000  # the cap; the suite's measure 6.9-15.3 KB
            assert cv2.imread(str(tmp_path / r["large"])) is not None
    # Errors against the truth are in the rows; the header counts them.
    assert all(by_id[i]["error"] is not None for i in by_id if i not in ("noise",))
    assert '<li class="ok">5 ok</li>' in text and '<li class="failed">1 failed</li>' in text
    assert "within 1px: 83%" in text  # 5 of 6: the failed pair counts as a miss
    # Offline: nothing is fetched from anywhere (no http, no CDN).
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)
    # Regenerating gives the same page, and removes the pictures it recorded writing that no row
    # uses any more; a file it did not write stays (issue 35.3: the folder may be a user's).
    ledger = tmp_path / "r_files" / ".homog-pictures.json"
    written = json.loads(ledger.read_text())["pictures"]
    assert sorted(written) == sorted(p.name for p in (tmp_path / "r_files").glob("*.jpg"))
    (tmp_path / "r_files" / "stale.jpg").write_bytes(b"x")
    ledger.write_text(json.dumps({"pictures": written + ["stale.jpg"]}))
    (tmp_path / "r_files" / "mine.jpg").write_bytes(b"a user's")
    assert _report(out, "-o", page, "--manifest", manifest).exit_code == 0
    assert page.read_text() == text and not (tmp_path / "r_files" / "stale.jpg").exists()
    assert (tmp_path / "r_files" / "mine.jpg").read_bytes() == b"a user's"


def test_the_picture_shows_the_recorded_h(batch_dir):
    # Drawn from the record's H at thumbnail scale (S_b H S_a^-1): on a pair that the H explains,
    # a's cells of the checkerboard look like b, so the picture is b; under a wrong H they do not.
    from homog_cli.io import load_results, read_image
    from homog_cli.report import report_data
    from homog_cli.report.thumbnails import draw_pictures

    out, _ = batch_dir
    rec = next(r for r in load_results(out / "results.ndjson") if r["status"] == "ok")
    row = report_data([rec], title="t").rows[0]
    thumb, _, kind, _ = draw_pictures(row)
    assert kind == "overlay"
    pic = cv2.imdecode(np.frombuffer(thumb, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    b = cv2.resize(read_image(rec["b"]), (pic.shape[1], pic.shape[0]), interpolation=cv2.INTER_AREA).astype(float)
    shifted = dict(row, H=(np.array([[1, 0, 6.0], [0, 1, 0], [0, 0, 1]]) @ np.array(row["H"])).tolist())
    bad = cv2.imdecode(np.frombuffer(draw_pictures(shifted)[0], np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)
    right, wrong = np.mean(np.abs(pic - b)), np.mean(np.abs(bad - b))
    assert right < 6.0, right  # grey levels; measured 2.1 (JPEG and resampling)
    assert wrong > 3 * right, (right, wrong)


def test_bad_folders_are_exit_2(tmp_path, batch_dir):
    out, manifest = batch_dir
    res = _report(tmp_path)
    assert res.exit_code == 2 and "no results.ndjson here" in res.stderr
    other = tmp_path / "other.csv"
    other.write_text("id,a,b\nx1,a.png,b.png\n")
    (tmp_path / "a.png").write_bytes(b"")
    res = _report(out, "-o", tmp_path / "r.html", "--manifest", other)
    assert res.exit_code == 2 and "another manifest" in res.stderr, res.output
    assert not (tmp_path / "r.html").exists()


@pytest.mark.slow
def test_eval_html(tmp_path):
    rows = read_manifest(SUITE / "manifest.csv")[:2]
    m = tmp_path / "m.csv"
    m.write_text("id,a,b,truth\n" + "".join(f"{r['id']},{r['a']},{r['b']},{r['truth']}\n" for r in rows))
    res = CliRunner().invoke(main, ["eval", str(m), "--html", str(tmp_path / "e.html"), "--no-escalate"])
    assert res.exit_code == 0, res.output
    text = (tmp_path / "e.html").read_text()
    assert "homog eval m.csv" in text and all(r["id"] in text for r in rows)
    assert len(list((tmp_path / "e_files").glob("*.jpg"))) == 4


# ----------------------------------------------------------------------------- in a real browser
def _browser():
    # In CI (.ci/run sets HOMOG_REQUIRE_BROWSER) a missing browser fails: the tests must run there.
    skip = pytest.fail if os.environ.get("HOMOG_REQUIRE_BROWSER") else pytest.skip
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        skip("no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        skip("playwright is not installed (pip install -e '.[test]')")
    return chromium, sync_playwright


@pytest.mark.slow
def test_the_page_in_chromium(batch_dir, tmp_path):
    chromium, sync_playwright = _browser()
    out, manifest = batch_dir
    page_path = tmp_path / "r.html"
    assert _report(out, "-o", page_path, "--manifest", manifest).exit_code == 0
    failed_ids = {"noise"}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        problems, requests = [], []
        page.on("console", lambda m: problems.append(m.text) if m.type in ("error", "warning") else None)
        page.on("pageerror", lambda e: problems.append(str(e)))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(page_path.as_uri())
        page.wait_for_load_state("load")
        assert problems == []
        assert requests and all(u.startswith("file://") for u in requests), requests
        # Accessibility basics: a real table with header cells; pictures named by their pair.
        assert page.locator("#pairs thead th[scope=col]").count() == 9
        alts = page.eval_on_selector_all("img.thumb", "els => els.map(e => e.alt)")
        assert alts and all(re.search(r"pair \S+", a) for a in alts)
        # Sorting by the error column: largest first, then smallest first.
        page.click("#pairs th[data-key=error] button")
        errs = page.eval_on_selector_all("#pairs tbody td:nth-child(4)", "els => els.map(e => e.textContent)")
        vals = [float(v) for v in errs if v]
        assert vals == sorted(vals, reverse=True) and len(vals) >= 4
        assert page.get_attribute("#pairs th[data-key=error]", "aria-sort") == "descending"
        page.click("#pairs th[data-key=error] button")
        vals = [float(v) for v in page.eval_on_selector_all("#pairs tbody td:nth-child(4)",
                                                             "els => els.map(e => e.textContent)") if v]
        assert vals == sorted(vals)
        # Filtering to failed shows exactly the failed pairs.
        page.select_option("#verdict", "failed")
        shown = set(page.eval_on_selector_all("#pairs tbody tr", "els => els.map(e => e.dataset.id)"))
        assert shown == failed_ids
        page.select_option("#verdict", "all")
        page.fill("#text", "noise")  # ids, reasons and paths
        shown = page.eval_on_selector_all("#pairs tbody tr", "els => els.map(e => e.dataset.id)")
        assert shown == ["noise"]
        page.fill("#text", "")
        # Every thumbnail decodes (lazy ones loaded first).
        page.evaluate("document.querySelectorAll('img.thumb').forEach(i => { i.loading = 'eager'; })")
        page.wait_for_function("[...document.querySelectorAll('img.thumb')].every(i => i.complete)")
        widths = page.eval_on_selector_all("img.thumb", "els => els.map(e => e.naturalWidth)")
        assert widths and all(w > 0 for w in widths), widths
        assert page.locator(".placeholder").count() == 1  # the pair whose image is gone
        # A click opens the larger picture.
        first_id = page.get_attribute("img.thumb", "alt").split()[-1]  # "... of pair ID"
        page.locator("img.thumb").first.click()
        assert page.locator("dialog#large[open]").count() == 1
        page.wait_for_function("document.querySelector('dialog#large img').naturalWidth > 0", timeout=10_000)
        large = page.get_attribute("dialog#large img", "src")
        assert large.endswith(".large.jpg") and first_id in page.inner_text("dialog#large p")
        fcp = page.evaluate("performance.getEntriesByName('first-contentful-paint').map(e => e.startTime)")
        shot = Path(os.environ.get("HOMOG_ARTIFACTS", tmp_path)) / "report.png"
        page.screenshot(path=str(shot))
        print(f"report screenshot: {shot}; first contentful paint: {fcp} ms")
        browser.close()
