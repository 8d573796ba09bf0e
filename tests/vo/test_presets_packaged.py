"""The VO presets ship in the package (a wheel install finds `--preset fast`), and the copies in
configs/vo/ that the docs point to are the same files."""
from __future__ import annotations

import filecmp
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

from stvo.vo.config import PRESET_DIR, PRESET_NAMES

REPO = Path(__file__).resolve().parents[2]
USER_COPIES = REPO / "configs" / "vo"
BUILD_INPUTS = ("pyproject.toml", "README.md", "stvo", "stvo_map", "viewers")  # what the wheel is built from


def test_user_copies_equal_the_packaged_presets():
    shipped = sorted(p.name for p in PRESET_DIR.glob("*.yaml"))
    assert "fast.yaml" in shipped and len(shipped) == len(PRESET_NAMES)
    assert sorted(p.name for p in USER_COPIES.glob("*.yaml")) == shipped
    differ = [n for n in shipped if not filecmp.cmp(PRESET_DIR / n, USER_COPIES / n, shallow=False)]
    assert not differ, (f"configs/vo/ and {PRESET_DIR.relative_to(REPO)}/ differ in {differ}: "
                        f"edit both (the package copy is the one --preset reads)")


def test_wheel_install_resolves_preset_fast(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in BUILD_INPUTS:
        (shutil.copytree if (REPO / name).is_dir() else shutil.copy)(REPO / name, src / name,
                                                                       **({"ignore": ignore} if (REPO / name).is_dir() else {}))
    env = dict(os.environ, PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, env=env, cwd=tmp_path)
    wheel = next((tmp_path / "dist").glob("stvo_map-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert {f"stvo/vo/presets/{n}.yaml" for n in PRESET_NAMES} <= names
        assert not any(n.startswith(("configs/", "tests/")) for n in names)
        z.extractall(tmp_path / "site")
    # the installed package alone (no repository on the path, another working folder)
    code = ("from stvo.vo.config import PRESET_NAMES, load_preset, preset_path; import stvo; "
            "print(stvo.__file__); print(preset_path('fast')); print(load_preset('fast').unique_inactive); "
            "print(','.join(PRESET_NAMES))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(tmp_path / "site")
    # -S: no site processing, so the project's editable install (a .pth hook) is not active; the
    # third-party packages come from the interpreter's site-packages folders, appended after the wheel
    out = subprocess.run([sys.executable, "-S", "-c", f"import sys; sys.path.extend({site.getsitepackages()!r}); {code}"],
                         check=True, env=env, cwd=tmp_path, capture_output=True, text=True).stdout.split("\n")
    site_dir = str(tmp_path / "site")
    assert out[0].startswith(site_dir) and out[1] == f"{site_dir}/stvo/vo/presets/fast.yaml"
    assert out[2] == "True"  # fast.yaml turns unique_inactive on
    assert out[3] == ",".join(PRESET_NAMES)

