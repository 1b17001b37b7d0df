"""The presets that ship with homog, found by name (``--config fast``): see :func:`homog_cli.io.read_config`."""
