"""One pair of a batch: its record (what made it, its key, its result), and where files go."""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from pathlib import Path

from .. import SCHEMA_VERSION
from ..config import Config
from ..errors import HomogError
from ..io import code_version, file_digest

__all__ = ["RESULTS_NAME", "META_NAME", "sanitise_id", "config_digest", "provenance", "pair_key", "missing_images",
           "run_pair"]

RESULTS_NAME = "results.ndjson"
#: The batch's own record in OUTDIR: config, seed, version and start time of the last run.
META_NAME = "batch.json"
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def sanitise_id(pair_id: str) -> str:
    """A file-name-safe form of a pair id that can never leave its folder.

    Characters outside ``[A-Za-z0-9._-]`` become ``_``, leading dots are dropped (no ``..``, no
    hidden files), the length is capped, and when anything changed a short hash of the original id
    is appended so that two ids never share a name.
    """
    safe = _SAFE.sub("_", pair_id).lstrip(".")[:80] or "pair"
    if safe != pair_id:
        safe = f"{safe}-{hashlib.sha256(pair_id.encode()).hexdigest()[:8]}"
    return safe


def config_digest(config: Config) -> str:
    """A short digest of the resolved config (every key, defaults included)."""
    return hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def provenance(row: dict, config: Config, seed: int) -> dict:
    """What made a record: the code (:func:`homog_cli.code_version`), the config's digest, the seed
    and both input files' size and SHA-256. Batch records carry it; ``resume`` compares it."""
    def file_id(path):
        try:
            size = os.stat(path).st_size
        except OSError:
            size = None
        return {"size": size, "sha256": file_digest(path)}

    return {"version": code_version(), "config_digest": config_digest(config), "seed": seed,
            "inputs": {"a": file_id(row["a"]), "b": file_id(row["b"])}}


def pair_key(row: dict, config: Config, seed: int, prov: dict | None = None) -> str:
    """What makes a result reusable: the id and its :func:`provenance` (the code, the config, the
    seed and the bytes of both images)."""
    prov = prov or provenance(row, config, seed)
    payload = {"id": row["id"], **prov}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _why_stale(rec: dict, prov: dict) -> str:
    """Why a record of the same id is not reused: what differs from the current provenance."""
    if rec.get("version") != prov["version"]:
        return "other code"
    if rec.get("config_digest") != prov["config_digest"]:
        return "another config"
    if rec.get("seed") != prov["seed"]:
        return "another seed"
    if rec.get("inputs") != prov["inputs"]:
        return "other input files"
    return "another key"


def run_pair(row: dict, config: Config, seed: int, out_dir: str | None = None, save_overlays: bool = False,
             key: str | None = None, prov: dict | None = None) -> dict:
    """Align one manifest row; never raises for a bad pair: the record says ``status: failed``."""
    from ..io import georeferenced_info, load_image, own_dir, write_image
    from ..pipeline import align_pair

    t0 = time.perf_counter()
    if os.environ.get("HOMOG_FAULT_CRASH_ID") == row["id"]:
        # Fault injection for the reliability tests: this worker dies the way an out-of-memory
        # kill or a crash in native code would, without cleanup.
        os._exit(70)
    rec = {"id": row["id"], "a": str(row["a"]), "b": str(row["b"]), "key": key, "seed": seed,
           "schema_version": SCHEMA_VERSION, "H": None, **(prov or {})}
    gone = missing_images(row)
    if gone:  # batch --skip-missing: recorded, not run; restoring the file changes the key
        rec.update(status="failed", error=f"{gone[0]}: no such file (restore it; --resume reruns the pair)",
                   missing=True, seconds=0.0)
        return rec
    try:
        pc = config.pipeline
        la = load_image(row["a"], pc.max_pixels, ignore_orientation=pc.ignore_orientation)
        a = la.pixels
        geo = georeferenced_info(row["b"])
        if geo is not None:
            # A georeferenced reference: located, then registered by window (homog_cli.georef).
            from ..georef import align_to_reference, geo_result

            g = align_to_reference(a, row["b"], config, rng=seed, label=f"pair {row['id']}")
            pair, b = g.pair, None
            rec["images"] = {"a": la.to_dict(), "b": geo.to_dict()}
            rec["geo"] = g.to_dict()
            d = geo_result(pair.to_dict(), g)
        else:
            lb = load_image(row["b"], pc.max_pixels, ignore_orientation=pc.ignore_orientation)
            b = lb.pixels
            rec["images"] = {"a": la.to_dict(), "b": lb.to_dict()}
            pair = align_pair(a, b, config, rng=seed, label=f"pair {row['id']}")
            d = pair.to_dict()
        rec.update(status="ok" if d["verdict"] != "failed" else "failed", H=d["H"], verdict=d["verdict"],
                   attempts=d["attempts"],
                   reasons=d["reasons"], n_features_a=d["n_features_a"], n_features_b=d["n_features_b"],
                   n_matches=d["n_matches"], n_inliers=d["n_inliers"], corner_uncertainty=d["corner_uncertainty"],
                   detector=d["detector"], work_scale=d["work_scale"], timings=d["timings"], size_a=d["size_a"],
                   size_b=d["size_b"], error_bound_px=d["error_bound_px"],
                   overlap_error_bound_px=d["overlap_error_bound_px"], photometric=d["photometric"])
        if d["verdict"] == "failed":
            rec["error"] = d.get("error") or pair.failure("a", "b")
        if save_overlays and out_dir is not None and d["verdict"] != "failed" and b is not None:
            from ..compose import overlay

            folder = own_dir(Path(out_dir) / "overlays", "overlays")
            write_image(folder / f"{sanitise_id(row['id'])}.png", overlay(a, b, pair.H))
    except HomogError as exc:
        ev = getattr(exc, "overlap", None)
        if ev:
            from ..pipeline import no_overlap_message

            rec.update(status="failed", error=no_overlap_message(ev, "a", "b"))
        else:
            rec.update(status="failed", error=str(exc).splitlines()[0])
    except MemoryError:
        # The machine's state, not the pair's: a retry (fewer workers, another machine) can pass.
        rec.update(status="failed", error="out of memory", retryable=True)
    except Exception as exc:  # a bug must not stop the batch either; it is recorded
        from ..errors import out_of_memory

        if out_of_memory(exc):  # OpenCV's or GDAL's allocation: the machine's state, as above
            rec.update(status="failed", error="out of memory", retryable=True)
        else:
            rec.update(status="failed", error=f"internal error: {type(exc).__name__}: {exc}", retryable=True)
    rec["seconds"] = round(time.perf_counter() - t0, 4)
    return rec


def missing_images(row: dict) -> list[str]:
    """The image paths of a manifest row that are not files."""
    return [str(row[k]) for k in ("a", "b") if not os.path.isfile(row[k])]


def _stored(rec: dict, out: Path) -> dict:
    """A record as the results file holds it: its image paths relative to OUTDIR, so that they
    resolve from there (:func:`homog_cli.io.load_results` resolves them back), wherever a reader
    runs from; absolute where no relative path leads there (another drive)."""
    d = dict(rec)
    base = os.path.abspath(out)
    for k in ("a", "b"):
        if isinstance(d.get(k), str):
            try:
                d[k] = Path(os.path.relpath(os.path.abspath(d[k]), base)).as_posix()
            except ValueError:
                d[k] = os.path.abspath(d[k])
    return d
