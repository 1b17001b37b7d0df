"""Shared pieces of the command line: the click group, error handling, shared options, output.

No maths here. Results go to stdout (or ``-o FILE``), logs and progress to stderr. Exit codes:
0 success, 1 an estimate could not be made (``HomogError``), 2 bad usage or unreadable input
(``InvalidInputError`` and click's usage errors), 3 an internal error. No traceback reaches the
user unless ``--debug``.
Heavy modules (numpy, OpenCV) are imported inside the commands so that ``homog --help`` is fast.
"""

from __future__ import annotations

import functools
import logging
import sys

import click

from .. import NOTICE, __version__

log = logging.getLogger("homog")

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERNAL = 0, 1, 2, 3


class _Ctx:
    """Process-wide CLI state: the flags -v/-q/--debug may come before or after the subcommand."""

    debug = False
    verbose = 0
    quiet = 0


def _setup_logging(verbose: int, quiet: int) -> None:
    logging.addLevelName(NOTICE, "NOTICE")
    level = NOTICE - 10 * verbose + 10 * quiet
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("homog: %(message)s"))
    root = logging.getLogger("homog")
    root.handlers[:] = [handler]
    root.setLevel(max(logging.DEBUG, min(level, logging.CRITICAL)))
    root.propagate = False
    # GDAL's own messages (through rasterio's loggers) are homog's to say: only with -vv, prefixed.
    gdal = logging.getLogger("rasterio")
    gdal.handlers[:] = [handler] if verbose >= 2 else [logging.NullHandler()]
    gdal.propagate = False


def _fail(message: str, code: int) -> None:
    click.echo(f"homog: error: {message}", err=True)
    sys.exit(code)


def signal_exit(signum: int) -> int:
    """The exit code of a run a signal ended, as a shell reports it: 128 + the signal's number
    (130 for Ctrl-C)."""
    return 128 + int(signum)


def _on_signal(signum, frame):
    from ..errors import Terminated

    raise Terminated(signum)


def _os_error_line(exc: OSError) -> str:
    """One line for an error the machine causes (disk full, quota, a file too large, no access)."""
    where = exc.filename if exc.filename else "standard output or a file being written"
    what = exc.strerror or str(exc)
    hint = {28: "free some space or write elsewhere", 122: "the disk quota is full", 27: "the file size limit "
            "(ulimit -f) was reached", 13: "check the permissions", 30: "the file system is read-only",
            5: "the device reported an input/output error"}.get(exc.errno, "check the path and the device")
    return f"{where}: {what} ({hint})"


OUT_OF_MEMORY = ("out of memory: the input is too large for this machine (lower --max-pixels or "
                 "--work-megapixels, or use fewer --workers)")


def handle_errors(func):
    """Turn library errors into one line on stderr and the documented exit code.

    ``InvalidInputError`` -> 2, any other ``HomogError`` -> 1, Ctrl-C -> 130, and any other
    exception (a bug in homog) -> 3 with "internal error, please report"; ``--debug`` re-raises
    instead, so that the traceback is shown.
    """

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from ..errors import HomogError, InvalidInputError, Terminated, out_of_memory, signal_of

        try:
            return func(*args, **kwargs)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except InvalidInputError as exc:
            if _Ctx.debug:
                raise
            _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, EXIT_USAGE)
        except HomogError as exc:
            if _Ctx.debug:
                raise
            _fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, EXIT_FAILED)
        except KeyboardInterrupt as exc:
            click.echo("homog: interrupted" if not isinstance(exc, Terminated) else
                       f"homog: terminated by signal {exc.signum}", err=True)
            sys.exit(signal_exit(signal_of(exc)))
        except MemoryError:
            # A resource, not a bug: the input is larger than this machine can hold.
            if _Ctx.debug:
                raise
            _fail(OUT_OF_MEMORY, EXIT_FAILED)
        except BrokenPipeError:
            # The reader of stdout went away (``| head``): nothing more to say to it.
            sys.exit(EXIT_OK)
        except OSError as exc:  # the machine's: a full disk, a quota, a size limit, a lost device
            if _Ctx.debug:
                raise
            _fail(_os_error_line(exc), EXIT_FAILED)
        except Exception as exc:  # a bug: its own exit code, never 1 ("no estimate")
            if _Ctx.debug:
                raise
            if out_of_memory(exc):  # OpenCV's or GDAL's allocation failed: the machine's, not a bug
                _fail(OUT_OF_MEMORY, EXIT_FAILED)
            first = str(exc).splitlines()[0] if str(exc) else ""
            _fail(f"internal error, please report: {type(exc).__name__}: {first} "
                  f"(run again with --debug for the traceback)", EXIT_INTERNAL)

    return wrapper


def _set_verbose(ctx, param, value):
    if value:
        _Ctx.verbose += value
        _setup_logging(_Ctx.verbose, _Ctx.quiet)


def _set_quiet(ctx, param, value):
    if value:
        _Ctx.quiet += value
        _setup_logging(_Ctx.verbose, _Ctx.quiet)


def _set_debug(ctx, param, value):
    if value:
        _Ctx.debug = True


def _add(func, opts):
    """Apply click option decorators in the order listed (the first is the first in --help)."""
    for opt in reversed(opts):
        func = opt(func)
    return func


def verbosity_options(func):
    """-v/-q/--debug, added to the group and to every subcommand (users type them at either end)."""
    return _add(func, [
        click.option("-v", "--verbose", count=True, expose_value=False, callback=_set_verbose, is_eager=True,
                     help="More log output on stderr (repeatable): -v each stage with its time and counts."),
        click.option("-q", "--quiet", count=True, expose_value=False, callback=_set_quiet, is_eager=True,
                     help="Less log output on stderr (repeatable)."),
        click.option("--debug", is_flag=True, expose_value=False, callback=_set_debug, is_eager=True,
                     help="Show tracebacks instead of one-line errors."),
    ])


#: The module of each command, imported when the command is asked for.
COMMANDS = {"align": "align", "batch": "batch", "demo": "demo", "estimate": "estimate", "eval": "evaluate", "fit": "fit",
            "match": "fit", "report": "report", "stitch": "stitch", "synth": "synth", "warp": "warp"}


class HomogGroup(click.Group):
    """A click group whose usage errors are one line on stderr (exit 2), like every other error,
    whose subcommands all take -v/-q/--debug, and which imports a command's module only when that
    command runs or is listed (``--help``, shell completion): 10-15 ms of every process."""

    def command(self, *args, **kwargs):
        register = super().command(*args, **kwargs)

        def decorator(func):
            return register(verbosity_options(func))

        return decorator

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(COMMANDS))

    def get_command(self, ctx, name):
        if name not in self.commands and name in COMMANDS:
            import importlib

            importlib.import_module(f"{__package__}.{COMMANDS[name]}")
        return super().get_command(ctx, name)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        _Ctx.debug, _Ctx.verbose, _Ctx.quiet = False, 0, 0
        _setup_logging(0, 0)
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.ClickException as exc:
            hint = ""
            ctx = getattr(exc, "ctx", None)
            if isinstance(exc, click.UsageError) and ctx is not None:
                hint = f" (see '{ctx.command_path} --help')"
            click.echo(f"homog: error: {exc.format_message()}{hint}", err=True)
            sys.exit(exc.exit_code)
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("homog: aborted", err=True)
            sys.exit(130)
        sys.exit(0)


def run() -> None:
    """The ``homog`` program: :data:`main`, then straight out of the process once its outputs are
    written and flushed, without the interpreter's teardown of numpy, OpenCV and every module (30
    ms of a 0.7 s command). Everything a command opens is closed by then (files, pools, dask
    clients); what the command printed is flushed first, and a reader that closed the pipe is
    not an error."""
    import os
    import signal

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _on_signal)
    code = 0
    try:
        main.main(prog_name="homog")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        pass
    except (ValueError, OSError) as exc:
        # What the command printed did not reach its destination (stdout on a full disk): the
        # result is lost, which is not success.
        if code == 0:
            try:
                sys.stderr.write(f"homog: error: {_os_error_line(exc) if isinstance(exc, OSError) else exc}\n")
            except (ValueError, OSError):
                pass
            code = EXIT_FAILED
    try:
        sys.stderr.flush()
    except (ValueError, OSError):
        pass
    logging.shutdown()
    os._exit(code)


def _print_version(ctx, param, value):
    if not value or ctx.resilient_parsing:
        return
    try:
        from .._kernels import BUILD
    except ImportError as exc:  # a checkout whose kernels are stale or were never built
        kernels = f"not loadable ({exc})"
    else:
        kernels = (f"compiled (Cython {BUILD['cython']}, {BUILD['compiler']}; {BUILD['instructions']}; "
                   f"from sources {BUILD['source_sha256'][:12]})")
    from ..io import code_version

    click.echo(f"homog, version {__version__}\ncode: {code_version()} (a digest of the source: batch records carry it)"
               f"\nkernels: {kernels}")
    ctx.exit()


@click.group(cls=HomogGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--version", is_flag=True, expose_value=False, is_eager=True, callback=_print_version,
              help="Show the version and which build of the estimator's kernels runs, and exit.")
@verbosity_options
def main() -> None:
    """Robust plane-homography estimation: align, warp and stitch images of a plane.

    H always maps the first image (a, source) to the second (b, destination):
    x_b ~ H @ [x_a, y_a, 1], pixel centres at integer coordinates, origin top-left.
    Exit codes: 0 success, 1 estimation failed, 2 bad usage or unreadable input, 3 internal error.
    -v/-q/--debug may be given before or after the command. Presets for --config: default, fast,
    accurate (or a TOML file of your own; see 'homog estimate --help').
    """


def _check_outputs(*paths, inputs=()) -> None:
    """Before any work: every output file that was asked for can be written (``-`` is stdout) and
    none of them is one of ``inputs``; standard input (``-``) feeds one input at most."""
    from ..errors import InvalidInputError
    from ..io import check_not_an_input, check_output_file

    if sum(str(p) == "-" for p in inputs if p) > 1:
        raise InvalidInputError("standard input (-) can feed one input only; give files for the others")

    for path in paths:
        if path and path != "-":
            check_not_an_input(path, inputs)
            check_output_file(path)


def wrote(path, detail: str | None = None) -> None:
    """The one line a file written gets, on stderr at the default level (``-q`` hides it):
    ``homog: wrote PATH (DETAIL)``. Standard output and devices are not files written."""
    from ..io import is_sink

    if path is None or str(path) == "-" or is_sink(path):
        return
    log.log(NOTICE, "wrote %s%s", path, f" ({detail})" if detail else "")


def write_or_print_json(obj, output, as_json: bool, *, json_only: bool = False) -> bool:
    """A result to ``-o FILE`` (by its extension: .json, .txt, .npy; ``json_only`` always writes
    JSON) and/or, with ``--json`` or ``-o -``, as JSON on stdout. Returns whether stdout got the
    JSON (then nothing else may go there)."""
    from ..io import to_json_text, write_json, write_result

    if output and output != "-":
        (write_json if json_only else write_result)(output, obj)
        wrote(output)
    to_stdout = as_json or output == "-"
    if to_stdout:
        click.echo(to_json_text(obj), nl=False)
    return to_stdout


def say(text: str, *, essential: str | None = None) -> None:
    """A human summary on stdout, silenced by ``-q``. ``essential`` is what ``-q`` still prints
    when stdout is the only place the result goes (the H of ``estimate A B -q`` without ``-o``)."""
    if _Ctx.quiet:
        if essential is not None:
            click.echo(essential)
        return
    click.echo(text)


def write_image_output(path, image, detail: str | None = None) -> None:
    """An image to ``path`` (format by extension; said in one "wrote" line), or as PNG bytes to
    stdout for ``-``."""
    from ..io import encode_image, write_image

    if path == "-":
        stream = sys.stdout.buffer
        stream.write(encode_image("stdout.png", image))
        stream.flush()
    else:
        write_image(path, image)
        wrote(path, detail or f"{image.shape[1]}x{image.shape[0]}")


def format_H(H) -> str:
    """H as an aligned, pasteable nested list (valid Python and JSON), one notation for every entry."""
    rows = ["[" + ", ".join(f"{v: .9e}" for v in row) + "]" for row in H]
    return "H = [" + (",\n     ".join(rows)) + "]"


class _Progress:
    """Progress on stderr: a bar redrawn in place on a terminal, a plain line every ``every`` items
    or 10 s otherwise (CI logs), at the NOTICE level so that ``-q`` silences it.

    It counts what the user asked for, each item once: a batch's pairs (with those an earlier run
    recorded, :meth:`already`), a mosaic's pairs (a pair retried with escalation is the same
    pair), an evaluation's pairs for each estimator in turn (:meth:`stage`). Called with one
    record per item done (a batch record, a stitch edge); with ``count="failed"`` it counts the
    records whose ``status`` (or ``verdict``) is not ok, with ``"verified"`` those whose is.
    """

    def __init__(self, total: int, label: str, unit: str = "pairs", every: int = 25, count: str = "failed"):
        self.total, self.label, self.unit, self.every, self.count = total, label, unit, every, count
        self.tty = sys.stderr.isatty() and log.isEnabledFor(NOTICE)
        self._reset()

    def _reset(self) -> None:
        import time

        self.state: dict = {}  # item -> whether it is counted (failed, or verified)
        self.pending: set = set()
        self.before = 0  # items done by an earlier run
        self.t0 = self.last = time.perf_counter()

    @property
    def done(self) -> int:
        return len(self.state)

    @property
    def counted(self) -> int:
        return sum(self.state.values())

    def _key(self, rec):
        if "id" in rec:
            return rec["id"]
        if "i" in rec and "j" in rec:
            return (rec["i"], rec["j"])
        return len(self.state)

    def _counts(self, rec) -> bool:
        return ((rec.get("status") or rec.get("verdict")) == "ok") == (self.count == "verified")

    def __call__(self, rec) -> None:
        import time

        self.state[self._key(rec)] = self._counts(rec)
        self.total = max(self.total, self.done)
        now = time.perf_counter()
        rate = (self.done - self.before) / max(now - self.t0, 1e-9)
        line = f"{self.label}: {self.done}/{self.total} {self.unit}, {rate:.2f}/s, {self.counted} {self.count}"
        if self.before:
            line += f" ({self.before} recorded before)"
        if self.tty:
            width = 24
            filled = round(width * self.done / max(self.total, 1))
            click.echo(f"\r[{'#' * filled}{'.' * (width - filled)}] {line}", err=True, nl=False)
        elif self.done == self.total or (self.done - self.before) % self.every == 0 or now - self.last >= 10:
            self.last = now
            log.log(NOTICE, line)

    def already(self, records) -> None:
        """Items an earlier run did (a batch's ``--resume``): counted as done, not in the rate."""
        for rec in records:
            self.state[self._key(rec)] = self._counts(rec)
        self.before = self.done

    def expect(self, keys) -> None:
        """These items are coming (stitching learns its pairs stage by stage; a pair already
        counted is not counted again)."""
        self.pending |= set(keys)
        self.total = len(self.pending | set(self.state))

    def stage(self, label: str, total: int) -> None:
        """A new round over ``total`` items (an evaluation's next estimator)."""
        self.close()
        self.label, self.total = label, total
        self._reset()

    def close(self) -> None:
        if self.tty and self.done:
            click.echo("", err=True)


def _correspondences(pair) -> str:
    """What ``pair.n_matches`` counts: tracked corners when tracking made the kept estimate."""
    return "tracked corners" if pair.detector.endswith("+track") else "matches"


# ----------------------------------------------------------------------------- verdicts
def bound_line(metrics: dict) -> str:
    """``error bound: 1.23 px at the corners, 0.45 px over the overlap (95%)`` or why there is none."""
    b = metrics.get("error_bound_px")
    if b is None:
        why = (metrics.get("bound") or {}).get("reason") or "not computed (no supported model)"
        return f"error bound: none ({why})"
    o = metrics.get("overlap_error_bound_px")
    return f"error bound: {b:.3f} px at the corners" + ("" if o is None else f", {o:.3f} px over the overlap") + " (95%)"


def report_verdict(quality, output, fail_on) -> None:
    """One stderr line for a suspect result, and a warning when its H goes to a file that cannot
    hold the verdict (.txt, .npy)."""
    if quality.verdict != "suspect":
        return
    log.warning("suspect: %s", "; ".join(quality.reasons))
    if output and output != "-" and not output.lower().endswith(".json"):
        log.warning("%s holds the matrix only: its verdict (suspect) is not in it; write .json to keep it", output)


def raise_if_fails(quality, fail_on) -> None:
    """Exit 1 (EstimationError) when the verdict is ``fail_on`` or worse (outputs are written)."""
    from ..errors import EstimationError
    from ..quality import Verdict

    # --fail-on V exits 1 on V or worse.
    if quality.verdict != "failed" and Verdict.parse(quality.verdict) <= fail_on:
        raise EstimationError(f"verdict {quality.verdict} (--fail-on {fail_on}): " + "; ".join(quality.reasons))
