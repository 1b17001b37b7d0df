"""The environment the benchmarks run their tools in."""
import os


def user_env() -> dict:
    """This environment as a user's shell has it: without PYTHONDONTWRITEBYTECODE, which this
    machine sets and which makes every Python process compile homog's modules again (0.2 s a
    process; a pip install writes the bytecode once)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env
