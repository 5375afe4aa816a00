"""Peer: OpenCV's point-pair-feature detector (Drost et al. 2010) + its ICP, on a batch of scans.

Standalone: it needs only numpy and opencv-contrib-python-headless (``cv2.ppf_match_3d``),
which conflicts with the project's opencv-python-headless, so `peers.py` runs it with the
python of its own virtual environment ``benchmarks/.peer-venv``. It trains the detector
once on the model and matches every scan of the batch, so the training is paid once.

Input, in one folder (written by `peers.py`)::

    job.json    {"model": "model.npy", "scans": ["SCENE.npy", ...], "out": "ppf.json"}
    model.npy   (N, 6) float32: model points (mm) and unit outward normals
    SCENE.npy   (M, 6) float32: scan points (mm) and unit normals (toward the sensor), one per scan

Output: ``out`` (JSON) holds the settings, the training time and, per scan, the best
pose (model -> scanner, 4 x 4, mm), its votes, its ICP residual, the number of results
and the milliseconds of matching and of ICP, measured here around the per-scan work.
One JSON line per finished scan also goes to stdout, for the caller's progress bar.

    benchmarks/.peer-venv/bin/python benchmarks/peer_ppf.py JOB_FOLDER [--relative-sampling-step 0.05] [...]

The defaults are those `peers.py` passes (`PeerSettings.for_part`) for the bundled bolt.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("job", type=Path, help="folder with job.json and the .npy clouds")
    parser.add_argument("--relative-sampling-step", type=float, default=0.05,
                        help="model sampling step, relative to the model's bounding box along each axis")
    parser.add_argument("--relative-distance-step", type=float, default=0.05,
                        help="distance quantization of the point pair features, relative to the diameter")
    parser.add_argument("--num-angles", type=int, default=30, help="angle quantization of the features")
    parser.add_argument("--scene-sample-step", type=float, default=1 / 5,
                        help="fraction of the (sampled) scene points used as reference points")
    parser.add_argument("--scene-distance", type=float, default=0.025,
                        help="scene sampling step, relative to the scene's own bounding box (OpenCV quantizes "
                             "each axis in this fraction of its extent)")
    parser.add_argument("--icp-top", type=int, default=3, help="results refined by ICP")
    parser.add_argument("--icp-iterations", type=int, default=100)
    parser.add_argument("--icp-tolerance", type=float, default=0.005)
    parser.add_argument("--icp-rejection-scale", type=float, default=2.5)
    parser.add_argument("--icp-levels", type=int, default=4)
    return parser.parse_args(argv)


def pose_record(pose) -> dict:
    return {"pose": np.asarray(pose.pose, dtype=float).tolist(), "votes": int(pose.numVotes),
            "residual": float(pose.residual)}


def main(argv=None) -> int:
    args = parse_args(argv)
    job = json.loads((args.job / "job.json").read_text())
    model = np.ascontiguousarray(np.load(args.job / job["model"]), dtype=np.float32)

    started = time.perf_counter()
    detector = cv2.ppf_match_3d_PPF3DDetector(args.relative_sampling_step, args.relative_distance_step,
                                              args.num_angles)
    detector.trainModel(model)
    train_ms = (time.perf_counter() - started) * 1e3
    icp = cv2.ppf_match_3d_ICP(args.icp_iterations, args.icp_tolerance, args.icp_rejection_scale, args.icp_levels)

    scans = []
    for name in job["scans"]:
        scene = np.ascontiguousarray(np.load(args.job / name), dtype=np.float32)
        began = time.perf_counter()
        results = detector.match(scene, args.scene_sample_step, args.scene_distance) if len(scene) else []
        matched = time.perf_counter()
        top = list(results[:args.icp_top])
        if top:
            # Refines the poses in place; OpenCV keeps them in the detector's (votes) order.
            _, top = icp.registerModelToScene(model, scene, top)
        refined = time.perf_counter()
        record = {"scan": name, "points": int(len(scene)), "results": len(results),
                  "best": pose_record(top[0]) if top else None,
                  "match_ms": round((matched - began) * 1e3, 2), "icp_ms": round((refined - matched) * 1e3, 2),
                  "ms": round((refined - began) * 1e3, 2)}
        scans.append(record)
        print(json.dumps({"done": name, "ms": record["ms"]}), flush=True)

    out = {"opencv": cv2.__version__, "settings": {k: v for k, v in vars(args).items() if k != "job"},
           "model_points": int(len(model)), "train_ms": round(train_ms, 2), "scans": scans}
    (args.job / job["out"]).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
