"""Run every benchmark in this folder; each writes its results to benchmarks/results/<name>.json.

    .venv/bin/python benchmarks/run_all.py [--skip-demo] [--px4 DIR]

The demo benchmark flies the paper's formation twice through the full stack (~6 minutes), the
body-frame one small5 14 times (~15 minutes), the shim-profile one PX4's two formation files on
the shim's PX4-calibrated profile 6 times each (~8 minutes); --skip-demo leaves them out.
--px4 DIR (a PX4 SITL build folder, e.g. ../shared/px4) adds small5 on real PX4 SITL + SIH
(~10 minutes).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--skip-demo", action="store_true", help="leave out the full-stack runs (demo, body frames)"
    )
    ap.add_argument("--px4", metavar="DIR", default=None, help="also run bench_px4.py on it")
    args = ap.parse_args()
    names: list[tuple[str, ...]] = [
        ("bench_lab.py",),
        ("bench_shim.py",),
        ("bench_companion.py",),
        ("bench_core_frame.py",),
        ("bench_security.py",),
    ]
    if not args.skip_demo:
        names += [("bench_demo.py",), ("bench_body_frames.py",), ("bench_shim_profile.py",)]
    if args.px4:
        names.append(("bench_px4.py", "--px4", args.px4))
    failed = []
    for name, *extra in names:
        print(f"== {name}", flush=True)
        rc = subprocess.call([sys.executable, str(HERE / name), *extra])
        if rc != 0:
            failed.append(f"{name} (exit {rc})")
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
