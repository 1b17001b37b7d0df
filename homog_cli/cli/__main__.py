"""``python -m homog_cli.cli``: the same as the ``homog`` command."""

from . import run

if __name__ == "__main__":  # pragma: no cover
    run()
