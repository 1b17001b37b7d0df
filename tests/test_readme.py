"""Every command the README shows runs as written: each line of its bash blocks (but the installs,
which CI itself runs) is run with bash in a fresh folder holding ``a.png`` and ``b.png``, the two
images of a plane the examples name, and must exit 0. A failure names the line."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    """The command lines of the README's bash blocks, in order; of a line that installs first,
    the commands after the install."""
    text = (ROOT / "README.md").read_text()
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if not line or line.startswith("#"):
                continue
            if "pip install" in line:
                rest = [part.strip() for part in line.split("&&")]
                rest = rest[max(i for i, p in enumerate(rest) if "pip install" in p) + 1:]
                line = " && ".join(p for p in rest if "pytest" not in p)
            if line:
                lines.append(line)
    return lines


def test_the_readme_shows_commands_of_every_kind():
    cmds = readme_commands()
    for command in ("demo", "estimate", "match", "fit", "warp", "stitch", "synth", "batch", "eval", "report"):
        assert any(re.match(rf"homog {command}\b", c) for c in cmds), command


@pytest.mark.slow
def test_every_command_of_the_readme_runs_as_written(tmp_path):
    from homog_cli.synthetic import render_scene

    scene = render_scene("easy", rng=11)
    cv2.imwrite(str(tmp_path / "a.png"), scene.image_a)
    cv2.imwrite(str(tmp_path / "b.png"), scene.image_b)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    assert shutil.which("homog", path=env["PATH"]), "the homog command is not installed beside this Python"
    for line in readme_commands():
        res = subprocess.run(["bash", "-c", line], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 0, f"README: `{line}` exited {res.returncode}:\n{res.stderr[-2000:]}"
