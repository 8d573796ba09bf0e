"""Byte-identity check of the VO outputs: sha256 of ``trajectory_tum.txt`` and ``keyframes.npz``.

Runs ``stvo-map run --matcher dis`` on KITTI 07 (first 100 frames, 616x184, preset kitti),
TartanAir P000 (100 frames) and a short synthetic sequence (``stvo-map synth``, 80 frames,
240x320), each in a fresh subprocess with one thread, and prints/records the hashes. Refactoring
commits must keep them; compare with a record made on the untouched tree:

    scripts/check_outputs_identical.py --record /tmp/vo_hashes_before.json
    scripts/check_outputs_identical.py --compare /tmp/vo_hashes_before.json   # exit 1 on a difference

``--data DIR`` is the folder with ``kitti/`` and ``tartanair/`` (default ``../shared/data`` next to
the project); sequences that are absent are skipped (and reported).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.io.run_dir import KEYFRAMES_FILE, TRAJECTORY_FILE  # noqa: E402

OUTPUTS = (TRAJECTORY_FILE, KEYFRAMES_FILE)


def sequences(data: Path, synth_dir: Path) -> dict[str, list[str]]:
    """name -> ``stvo-map run`` arguments (input first)."""
    return {
        "kitti07": [str(data / "kitti" / "sequences" / "07"), "--preset", "kitti", "--resize", "616x184",
                    "--max-frames", "100"],
        "tartanair_p000": [str(data / "tartanair" / "P000_320x240"), "--max-frames", "100"],
        "synthetic": [str(synth_dir)],
    }


def _cli(args: list[str]) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    subprocess.run([sys.executable, "-m", "stvo_map.cli", *args], check=True, env=env, cwd=str(REPO))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    ap.add_argument("--record", metavar="JSON", help="write the hashes here")
    ap.add_argument("--compare", metavar="JSON", help="compare with a recorded file (exit 1 on a difference)")
    ap.add_argument("--only", nargs="*", help="subset of the sequences")
    a = ap.parse_args()
    data = Path(a.data)
    hashes: dict[str, dict[str, str]] = {}
    with tempfile.TemporaryDirectory(prefix="stvo-identical-") as tmp:
        tmp = Path(tmp)
        synth = tmp / "synth"
        _cli(["synth", "--out", str(synth), "--frames", "80", "--seed", "3"])
        for name, args in sequences(data, synth).items():
            if a.only and name not in a.only:
                continue
            if not os.path.exists(args[0]):
                print(f"{name}: skipped ({args[0]} absent)")
                continue
            out = tmp / name
            t = time.perf_counter()
            _cli(["run", *args, "--out", str(out), "--matcher", "dis", "--quiet"])
            hashes[name] = {f: sha256(out / f) for f in OUTPUTS}
            print(f"{name} ({time.perf_counter() - t:.0f} s): " +
                  "  ".join(f"{f} {h[:16]}" for f, h in hashes[name].items()), flush=True)
    if a.record:
        Path(a.record).write_text(json.dumps(hashes, indent=2) + "\n")
    if a.compare:
        ref = json.loads(Path(a.compare).read_text())
        bad = [f"{n}/{f}" for n in hashes for f in OUTPUTS if ref.get(n, {}).get(f) != hashes[n][f]]
        if bad:
            print("DIFFERENT: " + ", ".join(bad))
            return 1
        print(f"identical to {a.compare} ({len(hashes)} sequences)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
