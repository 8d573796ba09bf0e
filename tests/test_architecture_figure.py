"""docs/images/architecture.png is what scripts/render_architecture.py draws today (re-render it
after changing the script), and the picture names only stages and files that exist."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("render_architecture", REPO / "scripts" / "render_architecture.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["render_architecture"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_committed_png_is_the_scripts_drawing(tmp_path):
    import matplotlib.image as mpimg

    mod = _script()
    out = mod.draw(tmp_path / "architecture.png")
    fresh, committed = mpimg.imread(out), mpimg.imread(REPO / "docs" / "images" / "architecture.png")
    assert fresh.shape == committed.shape, "re-render: .venv/bin/python scripts/render_architecture.py"
    # the same drawing (one letter taken from a box title moves the mean by 1.4e-4; the pinned matplotlib
    # rasterises identically, so the two are equal in practice)
    assert np.abs(fresh - committed).mean() < 1e-4, "re-render: .venv/bin/python scripts/render_architecture.py"


def test_edges_join_drawn_stages_of_existing_packages():
    mod = _script()
    keys = {n[0] for n in mod.NODES}
    assert all(a in keys and b in keys for a, b, _ in mod.EDGES)
    for _, _, _, pkg, title, _ in mod.NODES:
        if pkg in ("stvo", "stvo_map", "viewers") and title.startswith(pkg + "."):
            module = title.split(" ")[0].replace(".", "/")
            assert (REPO / module).is_dir() or (REPO / (module + ".py")).is_file(), title
