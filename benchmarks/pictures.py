"""The README's pictures of the demo's pick (``make pictures``, also run by ``make bench``).

    .venv/bin/python benchmarks/pictures.py [--seed 0] [--out benchmarks/results]

Runs `binpick demo` on its embedded defaults in a scratch folder and writes to `--out`:

- ``demo_overlay.png``: the demo's overlay (`registration.overlay`);
- ``demo_show.png``: the scan with its ground truth (`binpick show`);
- ``demo_pick_3d.png`` and ``demo_bin_3d.png``: the page of `binpick view` for the demo's pick,
  close up (``--close-up``) and on the whole bin, as headless Chromium draws it (Chromium from
  Debian's packages, ``make system``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.browser import BrowserConfig, HeadlessChromium  # noqa: E402
from registration.demo import run_demo  # noqa: E402
from registration.view import CLOSE_UP, ViewConfig, load_mesh, pick_figure, write_pick_html  # noqa: E402
from scanner.files import write_bytes_atomic  # noqa: E402
from scanner.io import read_scan  # noqa: E402

SCREENSHOT = BrowserConfig(width_px=1100, height_px=760)
PAGE_READY = "document.querySelector('.js-plotly-plot canvas') !== null"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0, help="seed of the demo's pile (default 0, the demo's)")
    parser.add_argument("--out", type=Path, default=HERE / "results", help="folder for the PNGs")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="binpick-pictures-") as work:
        work = Path(work)
        report = run_demo(work / "demo", seed=args.seed)
        write_bytes_atomic(args.out / "demo_overlay.png", report.overlay.read_bytes())

        from registration.cli import main as binpick

        binpick(["show", str(report.scan), "-o", str(work / "show.png")], standalone_mode=False)
        write_bytes_atomic(args.out / "demo_show.png", (work / "show.png").read_bytes())

        record = json.loads(report.results.read_text())
        scan = read_scan(report.scan)
        vertices, faces = load_mesh(None)
        with HeadlessChromium(SCREENSHOT) as browser:
            for name, close_up in (("demo_pick_3d.png", CLOSE_UP), ("demo_bin_3d.png", 0.0)):
                page = write_pick_html(pick_figure(scan, record, vertices, faces, ViewConfig(close_up=close_up)),
                                       work / "pick.html")
                tab = browser.open(page.resolve().as_uri(), ready=PAGE_READY)
                png, errors = tab.screenshot(), tab.errors()
                tab.close()
                if errors:
                    print("the page logged errors:\n" + "\n".join(errors))
                    return 1
                write_bytes_atomic(args.out / name, png)
    for name in ("demo_overlay.png", "demo_show.png", "demo_pick_3d.png", "demo_bin_3d.png"):
        print(f"wrote {args.out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
