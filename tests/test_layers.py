import subprocess
import sys


def test_core_imports_without_click():
    code = ("import sys; import homog_cli.geometry, homog_cli.solvers, homog_cli.errors, homog_cli.synthetic; "
            "assert 'click' not in sys.modules, 'click imported by the core'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_package_import_is_light():
    code = "import sys, homog_cli; assert 'numpy' not in sys.modules and 'cv2' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_module_is_light():
    # `homog --help` must stay fast: the CLI imports numpy, OpenCV and numba only inside commands.
    code = ("import sys, homog_cli.cli; heavy = [m for m in ('numpy', 'cv2', 'numba') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_lower_layers_do_not_import_upper_ones():
    # geometry/solvers/robust know nothing of images, files or click; features not of files.
    code = ("import sys; import homog_cli.robust, homog_cli.features, homog_cli.compose; "
            "bad = [m for m in ('homog_cli.io', 'homog_cli.pipeline', 'homog_cli.mosaic', 'homog_cli.cli', 'homog_cli.batch', 'click') "
            "if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
