"""The README's pictures, made by the project itself on its built-in demo.

Runs ``stvo-map demo`` (a synthetic textured room, 120 frames at 320x240, the ``dis`` matcher:
no weights, no data, no network) into a temporary folder and copies two of its renders into
``docs/images/``:

  readme_map.png         the TSDF mesh with the keyframe cameras (``render/map.png``)
  readme_trajectory.png  the trajectory against the ground truth (``render/trajectory.png``)

On the CPU a rerun gives the same images (the demo's outputs are deterministic there).

Usage:
    .venv/bin/python scripts/render_readme_images.py            # about 2 minutes on 2 cores
    .venv/bin/python scripts/render_readme_images.py --out DIR  # somewhere else
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.io.run_dir import RunDir  # noqa: E402

# what the README shows: the demo's map render and trajectory figure, and their names under docs/images/
README_MAP, README_TRAJECTORY = "readme_map.png", "readme_trajectory.png"
DEMO_RUN = "run"  # the demo's run folder name (it appears in the trajectory figure's title)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(REPO / "docs" / "images"), help="folder for the images (default docs/images)")
    args = ap.parse_args(argv)
    from stvo_map.cli import main as cli_main

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="stvo-readme-") as tmp:
        rc = cli_main(["demo", "--out", tmp])
        if rc != 0:
            print(f"render_readme_images: stvo-map demo exited {rc}", file=sys.stderr)
            return rc
        render = RunDir(Path(tmp) / DEMO_RUN).render_dir()
        for src, dst in ((render.image("map"), README_MAP), (render.trajectory, README_TRAJECTORY)):
            shutil.copyfile(src, out / dst)
            print(f"wrote {out / dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
