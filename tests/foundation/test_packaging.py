"""The distribution installs the project under the `vlnav` name only (issue 31, step 0).

A real wheel is built from the checkout and installed, without its dependencies, into a fresh virtual
environment: what a user's `pip install` puts into site-packages is read back with `pip show -f`.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from vlnav_testing import IN_TREE_BUILDS

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.xdist_group(IN_TREE_BUILDS)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # --no-build-isolation: setuptools from this environment (no registry needed); the build dir goes to tmp.
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=240,
    )
    (found,) = out.glob("vlnav-*.whl")
    return found


def test_the_wheel_holds_one_top_level_package(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"vlnav"}
    assert "vlnav/common/bus.py" in names and "vlnav/services/cli.py" in names
    # Package data travels: the kept sim-siglip and the expert checkpoints.
    assert any(n.startswith("vlnav/services/encoder/models/sim-siglip/") for n in names)
    assert any(n.startswith("vlnav/services/expert/checkpoints/") and n.endswith(".zip") for n in names)
    meta = {n.rsplit("/", 1)[1]: n for n in names if ".dist-info/" in n}
    text = zipfile.ZipFile(wheel).read(meta["entry_points.txt"]).decode()
    assert "vlnav = vlnav.services.cli:main" in text
    assert "vlnav = vlnav.common.gym_env:register_envs" in text
    assert zipfile.ZipFile(wheel).read(meta["top_level.txt"]).decode().split() == ["vlnav"]


def test_pip_show_lists_nothing_generic_at_the_top(wheel: Path, tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--python", str(py)]
    subprocess.run([*pip, "install", "-q", "--no-deps", "--no-index", str(wheel)], check=True, timeout=240)
    shown = subprocess.run([*pip, "show", "-f", "vlnav"], check=True, capture_output=True, text=True).stdout
    files = [line.strip() for line in shown.split("Files:", 1)[1].splitlines() if line.strip()]
    tops = {f.split("/")[0] for f in files if not f.startswith("..")}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"vlnav"}
    assert not any(f.startswith(("common/", "services/")) for f in files)
    # The package itself imports there (its __init__ needs nothing but the standard library).
    code = "import vlnav, vlnav.common; print(vlnav.__version__, vlnav.common.__file__)"
    out = subprocess.run([str(py), "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    assert out.split()[0] == "0.1.0" and "site-packages/vlnav/common/__init__.py" in out
