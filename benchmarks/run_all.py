"""Every benchmark in turn, each writing its report to benchmarks/results/ (``make bench``).

    .venv/bin/python benchmarks/run_all.py [--quick]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FULL = [
    ["build_speed.py"],
    ["locate_speed.py"],
    ["accuracy.py", "--count", "50"],
    ["thesis_tests.py"],
    ["peers.py", "--scenes", "20"],
    ["parts.py", "--count", "10"],
    ["memory.py"],
    ["faults.py"],
    ["serve_load.py"],
]
QUICK = [
    ["build_speed.py", "--repeats", "2"],
    ["locate_speed.py", "--scans", "5", "--repeats", "2"],
    ["accuracy.py", "--count", "3"],
    ["thesis_tests.py", "--quick"],
    ["peers.py", "--quick"],
    ["parts.py", "--count", "1", "--parts", "washer,nut", "--sets", "pile,rim"],
    ["memory.py", "--scans", "1"],
    ["faults.py"],
    ["serve_load.py", "--requests", "8", "--scans", "2"],
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a few scenes each, to check that they run")
    args = parser.parse_args(argv)
    failed = []
    scratch = tempfile.mkdtemp(prefix="binpick-bench-") if args.quick else None
    for script, *options in QUICK if args.quick else FULL:
        if scratch:  # quick runs only check that the scripts run: their reports go elsewhere
            options += ["--out", str(Path(scratch) / script.replace(".py", ".md"))]
        print(f"== {script} {' '.join(options)}", flush=True)
        if subprocess.run([sys.executable, str(HERE / script), *options]).returncode != 0:
            failed.append(script)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
