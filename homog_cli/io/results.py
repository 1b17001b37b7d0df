"""Results: JSON (results, truth, views, baselines), homography files (JSON, 3x3 text, NPY), presets.

JSON is written with sorted keys and a final newline, so that the same result gives the same
bytes; reading accepts what homog and the usual ground-truth datasets write.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from .files import (_np_load, _npy_bytes, atomic_write_bytes, atomic_write_text, check_output_file, is_sink, read_stdin_text,
                    read_text)


# ----------------------------------------------------------------------------- what made a result
_CODE_VERSION = None


def code_version() -> str:
    """The package version with a digest of the code that runs: ``0.2.0+1a2b3c4d5e6f``.

    The digest covers every source file of the package (Python, the Cython kernels' source, the
    presets and schemas), so it moves with any change to the code, between releases too. Results
    carry it as ``version``; ``homog batch --resume`` reruns the pairs that other code recorded.
    """
    global _CODE_VERSION
    if _CODE_VERSION is None:
        from .. import __version__
        from .files import tree_digest

        package = Path(__file__).resolve().parents[1]
        _CODE_VERSION = f"{__version__}+{tree_digest(package, ('.py', '.pyx', '.pxd', '.pxi', '.toml', '.json'))[:12]}"
    return _CODE_VERSION


# ----------------------------------------------------------------------------- JSON and homographies
def to_json_text(obj) -> str:
    """Stable, pretty JSON with a final newline (sorted keys: byte-identical reruns)."""
    return json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_json(path, obj) -> Path:
    """Write ``obj`` as JSON, atomically."""
    return atomic_write_text(path, to_json_text(obj))


def parse_json(text: str, name: str):
    """JSON text, or InvalidInputError naming ``name``: not JSON, or nested too deeply for the
    parser (100 000 brackets: Python's recursion limit, not a crash)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{name}: not valid JSON ({exc})") from exc
    except RecursionError as exc:
        raise InvalidInputError(f"{name}: JSON nested too deeply to read") from exc


def read_json(path, *, regular: bool = False):
    """Read a JSON file (``regular``: refuse a FIFO or a device, as :func:`read_bytes` does).

    Raises
    ------
    InvalidInputError
        If the file is missing, unreadable or not JSON.
    """
    return parse_json(read_text(path, "JSON file", regular=regular), str(path))


def read_homography(path) -> np.ndarray:
    """Read a homography: JSON with an ``"H"`` key (as homog writes), a plain 3x3 text file (as
    ``numpy.savetxt``, OpenCV's samples and the Oxford/HPatches ground truth), or a ``.npy`` 3x3;
    ``-`` is standard input (JSON or text, told apart by the content:
    ``homog estimate A B -o - | homog warp A --H - ...``).

    Raises
    ------
    InvalidInputError
        If the file is missing or does not hold a finite, invertible 3x3 matrix, or holds a failed
        result (``"H": null``, as a failed ``homog estimate`` writes), saying so with its verdict.
    """
    from ..geometry import check_homography

    if str(path) == "-":
        text, name = read_stdin_text("homography"), "stdin"
    else:
        path = Path(path)
        if path.suffix.lower() == ".npy":
            return check_homography(_np_load(path, "homography file"), str(path))
        text, name = read_text(path, "homography file"), str(path)
    stripped = text.lstrip()
    if stripped.startswith("{"):
        obj = parse_json(text, name)
        if not isinstance(obj, dict) or "H" not in obj:
            raise InvalidInputError(f"{name}: JSON without an 'H' key")
        H = obj["H"]
        if H is None:  # a failed result: say so, not "expected shape (3, 3)"
            reasons = obj.get("reasons") or []
            why = f" ({'; '.join(map(str, reasons[:3]))})" if reasons else ""
            raise InvalidInputError(f"{name}: this estimate failed (verdict {obj.get('verdict', 'failed')}){why}; "
                                    "it holds no homography")
    else:
        try:
            H = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise InvalidInputError(f"{name}: expected 3 rows of 3 numbers") from exc
    try:
        return check_homography(H, name)
    except InvalidInputError:
        raise
    except Exception as exc:  # ragged lists inside JSON
        raise InvalidInputError(f"{name}: expected a 3x3 matrix") from exc


def read_truth(path) -> tuple[np.ndarray, dict]:
    """Read a ground-truth file: its homography (:func:`read_homography`) and, for a JSON truth,
    the whole object (``homog synth`` records there the model violations and the cameras that
    define the true mapping); ``{}`` for a plain matrix file.

    Raises
    ------
    InvalidInputError
        As :func:`read_homography`.
    """
    H = read_homography(path)
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return H, {}
    text = read_text(path, "homography file", regular=True)
    return H, (parse_json(text, str(path)) if text.lstrip().startswith("{") else {})


#: What ``-o`` writes for a result that holds an H, by extension.
RESULT_FORMATS = (".json", ".txt", ".npy")


def check_result_path(path) -> Path | None:
    """Before any work: ``path`` (``-`` = standard output) names a format of :data:`RESULT_FORMATS`
    and can be written.

    Raises
    ------
    InvalidInputError
        Naming the formats, or the folder that cannot be written.
    """
    if path is None or str(path) == "-":
        return None
    _result_format(path)
    return check_output_file(path)


def _result_format(path) -> str:
    """The extension of a result path, one of :data:`RESULT_FORMATS` (a sink without one, such as
    ``/dev/null``, takes JSON), or InvalidInputError."""
    ext = Path(path).suffix.lower()
    if not ext and is_sink(path):
        return ".json"
    if ext not in RESULT_FORMATS:
        raise InvalidInputError(f"{path}: unknown output format {ext or '(no extension)'!r}; expected .json (the "
                                f"whole result), .txt (H as 3x3 text) or .npy (H as a 3x3 array), or - for JSON "
                                f"on standard output")
    return ext


def format_homography(H: np.ndarray) -> str:
    """H as three lines of three numbers (full precision), as ``numpy.loadtxt`` and ``homog warp --H`` read."""
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in np.asarray(H, np.float64))


def write_result(path, obj: dict) -> Path:
    """Write a result by the extension of ``path``: ``.json`` the whole object, ``.txt`` or ``.npy``
    its ``H`` only.

    Raises
    ------
    InvalidInputError
        An unknown extension, or ``.txt``/``.npy`` for a result without an H (a failed one).
    """
    ext = _result_format(path)
    if ext == ".json":
        return write_json(path, obj)
    if obj.get("H") is None:
        raise InvalidInputError(f"{path}: the result holds no H (it failed), so there is no matrix to write")
    H = np.asarray(obj["H"], np.float64)
    if ext == ".txt":
        return atomic_write_text(path, format_homography(H))
    return atomic_write_bytes(path, _npy_bytes(H))


# ----------------------------------------------------------------------------- text, configs, matches
def read_config(spec):
    """A :class:`~homog_cli.config.Config` from a preset over the built-in defaults: a name of
    :data:`homog_cli.config.PRESETS` (``--config fast``: package data, found from any folder) or
    the path of a TOML file (``--config ./fast`` reads a file even where the name is a preset's), or
    ``-`` for standard input.

    Raises
    ------
    InvalidInputError
        A file that does not exist (naming the presets), cannot be read, or is not a valid
        preset (see :func:`homog_cli.config.load_config`).
    """
    from ..config import PRESETS, load_config

    spec = str(spec)
    if spec == "-":  # --config -: the TOML on standard input
        return load_config(read_stdin_text("config (TOML)"), where="stdin")
    if spec in PRESETS:
        from importlib.resources import files

        return load_config(files("homog_cli.presets").joinpath(f"{spec}.toml").read_text(encoding="utf-8"),
                           where=f"preset {spec}")
    if not Path(spec).exists():
        raise InvalidInputError(f"{spec}: no such preset or config file (presets: {', '.join(PRESETS)})")
    return load_config(read_text(spec, "config file"), where=spec)


def read_views(path) -> dict:
    """A ``views.json``: ``{"reference": k, "views": [{"image", "H"}]}`` with each ``H`` as a
    (3, 3) float64 array (maps the view into the reference view) and ``image`` resolved against
    the file's folder.

    Raises
    ------
    InvalidInputError
        An unreadable file, or one without a reference index and a 3x3 H per view.
    """
    import numpy as np

    path = Path(path)
    d = read_json(path)
    try:
        views = [{"image": str(path.parent / v["image"]), "H": np.asarray(v["H"], dtype=np.float64)}
                 for v in d["views"]]
        ref = int(d["reference"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(f"{path}: expected {{'reference': k, 'views': [{{'image', 'H'}}, ...]}}") from exc
    if not 0 <= ref < len(views) or any(v["H"].shape != (3, 3) for v in views):
        raise InvalidInputError(f"{path}: expected a reference index below {len(views)} and a 3x3 H per view")
    return dict(d, reference=ref, views=views)


_VERDICTS = ("ok", "suspect", "failed")


def _sane_record(rec) -> dict | None:
    """A record as homog writes them, or None for a line that is not one (crafted, or another
    program's): an id that is text (a number is read as its text), a known status and verdict, an
    H that is null or 3x3 numbers, reasons as a list of text, images as an object. Readers
    (report, eval, resume) can then trust the shape."""
    if not isinstance(rec, dict):
        return None
    pid = rec.get("id")
    if isinstance(pid, bool) or not isinstance(pid, (str, int)) or pid == "":
        return None
    rec["id"] = str(pid)
    if rec.get("status", "failed") not in ("ok", "failed") or rec.get("verdict", "failed") not in (*_VERDICTS, None):
        return None
    H = rec.get("H")
    if H is not None:
        ok = (isinstance(H, list) and len(H) == 3 and all(isinstance(r, list) and len(r) == 3 for r in H)
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in H for v in r))
        if not ok:
            return None
    for key in ("a", "b", "error"):
        if rec.get(key) is not None and not isinstance(rec[key], str):
            return None
    reasons = rec.get("reasons")
    if reasons is not None:
        if not isinstance(reasons, list):
            return None
        rec["reasons"] = [str(r) for r in reasons]
    for key in ("images", "inputs", "timings", "geo"):
        if rec.get(key) is not None and not isinstance(rec[key], dict):
            return None
    return rec


def _resolved(rec: dict, folder: Path) -> dict:
    """A record's image paths as this process reaches them: records of schema 2 and later hold
    them relative to the results file's folder (OUTDIR); earlier ones as the batch was given them."""
    version = rec.get("schema_version")
    if not (isinstance(version, int) and not isinstance(version, bool) and version >= 2):
        return rec
    for k in ("a", "b"):
        p = rec.get(k)
        if isinstance(p, str) and p and not os.path.isabs(p):
            rec[k] = os.path.normpath(os.path.join(folder, p))
    return rec


def load_results(path, *, count_unreadable: bool = False):
    """The records of a ``results.ndjson``: complete, parseable lines holding an ``id`` (a torn
    last line is dropped), their image paths resolved against the file's folder (where a batch
    records them relative to); an empty list when the file does not exist. With ``count_unreadable``,
    ``(records, number of non-empty lines left out)``.

    Raises
    ------
    InvalidInputError
        The file exists and cannot be read.
    """
    path = Path(path)
    if not path.exists():
        return ([], 0) if count_unreadable else []
    text = read_text(path, "results file", errors="replace", regular=True)
    out, bad = [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            bad += 1
            continue
        rec = _sane_record(rec)
        if rec is not None:
            out.append(_resolved(rec, path.parent))
        else:
            bad += 1
    return (out, bad) if count_unreadable else out
