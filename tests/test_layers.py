import subprocess
import sys


def test_core_imports_without_click():
    code = ("import sys; import homog_cli.geometry, homog_cli.solvers, homog_cli.errors, homog_cli.synthetic; "
            "assert 'click' not in sys.modules, 'click imported by the core'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_package_import_is_light():
    code = "import sys, homog_cli; assert 'numpy' not in sys.modules and 'cv2' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
