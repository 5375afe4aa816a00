"""Execute `notebooks/rough_vs_refined.ipynb` and save it with its outputs (``make notebook``).

    .venv/bin/python benchmarks/notebook.py [--scenes 30] [--step 5] [--figure PNG] [--out IPYNB]

The notebook runs in a fresh kernel of this interpreter, from the repository, on the default
database and the given number of seeded scenes; the executed notebook replaces the committed one
(through a temporary file, so a failed run leaves it as it was), and the output of its cell tagged
``main-figure`` is written as a PNG for the README.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from scanner.files import write_bytes_atomic, write_text_atomic  # noqa: E402

NOTEBOOK = ROOT / "notebooks" / "rough_vs_refined.ipynb"
FIGURE = HERE / "results" / "rough_vs_refined.png"
MAIN_FIGURE_TAG = "main-figure"
KERNEL_NAME = "binpick"
CELL_TIMEOUT_S = 1800


def kernel_spec(folder: Path) -> Path:
    """A kernel spec running this very interpreter (the venv's, where binpick is installed)."""
    spec = folder / "kernels" / KERNEL_NAME
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (binpick)", "language": "python"}))
    return folder


def execute(notebook_path: Path, scenes: int, step_deg: float, workdir: Path):
    """The notebook executed top to bottom with `scenes` scenes and a database of `step_deg`."""
    import nbclient
    import nbformat

    os.environ["BINPICK_NOTEBOOK_SCENES"] = str(scenes)
    os.environ["BINPICK_NOTEBOOK_STEP"] = f"{step_deg:g}"
    os.environ["JUPYTER_PATH"] = str(kernel_spec(workdir / "jupyter"))
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    notebook = nbformat.read(str(notebook_path), as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME,
                                     record_timing=False, resources={"metadata": {"path": str(ROOT / "notebooks")}})
    client.execute()
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3 (binpick)", "language": "python"}
    return notebook


def main_figure(notebook) -> bytes:
    """The PNG output of the cell tagged ``main-figure``."""
    for cell in notebook.cells:
        if MAIN_FIGURE_TAG in cell.get("metadata", {}).get("tags", []):
            for output in cell.get("outputs", []):
                if "image/png" in output.get("data", {}):
                    return base64.b64decode(output["data"]["image/png"])
    raise RuntimeError(f"no cell tagged {MAIN_FIGURE_TAG!r} drew a PNG")


def main(argv=None) -> int:
    import nbformat

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=30, help="seeded scenes (default 30)")
    parser.add_argument("--step", type=float, default=5.0, help="database step in degrees (default 5, the default)")
    parser.add_argument("--out", type=Path, default=NOTEBOOK, help="executed notebook to write (default: in place)")
    parser.add_argument("--figure", type=Path, default=FIGURE, help="PNG of the main figure")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="binpick-notebook-") as work:
        notebook = execute(NOTEBOOK, args.scenes, args.step, Path(work))
    write_text_atomic(args.out, nbformat.writes(notebook) + "\n")
    write_bytes_atomic(args.figure, main_figure(notebook))
    print(f"executed {NOTEBOOK.name} on {args.scenes} scenes (step {args.step:g} deg) in "
          f"{time.perf_counter() - started:.0f} s: wrote {args.out} and {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
