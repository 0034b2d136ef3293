"""What ``pip install .`` puts into site-packages: the ``mpca`` namespace and nothing else beside it (PyPI has
distributions that own top-level ``schemas`` and ``service``), with the vehicle files and the dialect inside."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_wheel_installs_only_the_mpca_namespace(tmp_path):
    source = tmp_path / "source"    # a clean copy: an in-tree build/ would carry stale files into the wheel
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    for folder in ("schemas", "service", "sim_client"):
        shutil.copytree(ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path), str(source)], check=True, capture_output=True, timeout=300)
    wheel = next(tmp_path.glob("mpca_allocator-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert top == {"mpca"}
    assert "mpca/__init__.py" not in names      # a namespace: its subpackages are the repository's folders
    for expected in ("mpca/schemas/contract.py", "mpca/schemas/vehicles/x40a.toml", "mpca/schemas/mpca.xml",
                     "mpca/service/allocation/mpca.py", "mpca/sim_client/loop.py", "mpca/sim_client/campaign/cli.py",
                     "mpca/schemas/campaigns/example.toml"):
        assert expected in names
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "mpca-allocator = mpca.service.cli:main" in entry_points
    assert "mpca-sim = mpca.sim_client.cli:main" in entry_points
    assert "mpca-campaign = mpca.sim_client.campaign.cli:main" in entry_points
