"""A bounded load test of `binpick serve` on the loopback address: latency, throughput, nothing lost or mixed up.

    .venv/bin/python benchmarks/serve_load.py [--requests 120] [--clients 4] [--scans 8]

Starts ``binpick serve`` (the 5-degree bolt database, a suction cup, the bin of the
scenes) on a free port of 127.0.0.1, asks it once for each scan of the ``rim`` scene
set (the reference answers, one at a time), then sends a fixed count of requests from
a few client threads at once, each for a scan chosen in turn, in turn by path, as
base64 JSON and as a multipart upload. Every answer must be a 200 for the scan it was
asked for (its ``scan`` field) with the reference's picks and grasps (the server is
deterministic): an answer that never came is lost, one with another scan's picks is
mixed up. Then SIGTERM, which must end the server with status 0. Reports latency
p50/p90/p99 (from sending to the whole answer, waiting for the one worker included),
the server's own time per scan, and throughput. Writes benchmarks/results/serve.md.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.report import machine_line, write_report  # noqa: E402
from benchmarks.scenes import scene_set  # noqa: E402
from database.build import DatabaseConfig  # noqa: E402
from database.cache import cache_dir, cache_key, cached_database  # noqa: E402
from registration.grasp import SuctionCup  # noqa: E402
from scanner.parts import bundled_bolt  # noqa: E402

GRIPPER = SuctionCup(radius_mm=2.0, length_mm=30.0)
MODES = ("path", "base64", "multipart")
REQUEST_TIMEOUT_S = 120.0
STARTUP_TIMEOUT_S = 180.0
RUN_DEADLINE_S = 1800.0


def start_server(args: list[str]) -> tuple[subprocess.Popen, str, list[str]]:
    """`binpick serve` on a free port; its URL once it listens, and its log as it comes."""
    process = subprocess.Popen([sys.executable, "-m", "registration.cli", "serve", *args], cwd=ROOT,
                               env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    log: list[str] = []
    threading.Thread(target=lambda: log.extend(process.stderr), daemon=True).start()
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while not any("listening on" in line for line in log):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise RuntimeError("binpick serve did not start:\n" + "".join(log))
        time.sleep(0.05)
    url = re.search(r"http://\S+", next(line for line in log if "listening on" in line)).group(0)
    return process, url, log


def ask(client: httpx.Client, path: Path, mode: str) -> httpx.Response:
    """POST /locate for the scan at `path`, sent as `mode`."""
    if mode == "path":
        return client.post("/locate", json={"scan": str(path)})
    calibration = path.with_suffix(".json").read_text()
    if mode == "base64":
        return client.post("/locate", json={"data": base64.b64encode(path.read_bytes()).decode(), "format": "png",
                                            "calibration": json.loads(calibration), "name": str(path)})
    return client.post("/locate", files={"scan": (path.name, path.read_bytes(), "image/png"),
                                         "calibration": (path.with_suffix(".json").name, calibration)},
                       data={"name": str(path)})


def same_answer(record: dict, reference: dict) -> bool:
    """The same scan, status, picks (poses to 1e-9) and grasps."""
    if record.get("scan") != reference["scan"] or record.get("status") != reference["status"]:
        return False
    if len(record["picks"]) != len(reference["picks"]):
        return False
    return all(np.allclose(a["pose"], b["pose"], atol=1e-9) and a.get("grasp") == b.get("grasp")
               for a, b in zip(record["picks"], reference["picks"]))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=120)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--scans", type=int, default=8)
    parser.add_argument("--seed", type=int, default=7000)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "serve.md"))
    args = parser.parse_args(argv)

    scenes = scene_set("rim", args.scans, args.seed)
    bolt = bundled_bolt()
    config = DatabaseConfig(step_deg=5.0, symmetry=bolt.symmetry)
    calibration = scenes[0].scan.calibration
    database, _ = cached_database(bolt.mesh, calibration, config, bolt.name)
    db_path = cache_dir() / f"{bolt.name}-{cache_key(bolt.mesh, calibration, config)}.npz"
    with tempfile.TemporaryDirectory(prefix="binpick-serve-load-") as folder:
        gripper_path = GRIPPER.save(Path(folder) / "gripper.json")
        bin_path = Path(folder) / "bin.json"
        bin_path.write_text(json.dumps(scenes[0].truth["bin"]))
        process, url, log = start_server(["--db", str(db_path), "--gripper", str(gripper_path), "--bin",
                                          str(bin_path), "--port", "0", "--timeout-s", str(REQUEST_TIMEOUT_S)])
        try:
            with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S) as client:
                references, alone_ms = {}, []
                for scene in scenes:  # one at a time: the answers every later one must equal
                    sent = time.perf_counter()
                    answer = ask(client, scene.path, "path")
                    assert answer.status_code == 200, answer.text
                    references[scene.path] = answer.json()
                    alone_ms.append(((time.perf_counter() - sent) * 1e3, answer.json()["timing_ms"]["total"]))
            plan = [(scenes[(7 * k) % len(scenes)].path, MODES[k % len(MODES)]) for k in range(args.requests)]
            outcomes: dict[int, tuple] = {}
            started = time.perf_counter()
            deadline = time.monotonic() + RUN_DEADLINE_S

            def client_thread(first: int) -> None:
                with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S) as own:
                    for k in range(first, len(plan), args.clients):
                        if time.monotonic() > deadline:
                            return
                        path, mode = plan[k]
                        sent = time.perf_counter()
                        try:
                            answer = ask(own, path, mode)
                            outcomes[k] = (time.perf_counter() - sent, answer.status_code, answer.json())
                        except (httpx.HTTPError, json.JSONDecodeError) as exc:
                            outcomes[k] = (time.perf_counter() - sent, None, {"error": str(exc)})
            threads = [threading.Thread(target=client_thread, args=(c,)) for c in range(args.clients)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            wall_s = time.perf_counter() - started
        finally:
            process.send_signal(signal.SIGTERM)
            try:
                exit_status = process.wait(60)
            except subprocess.TimeoutExpired:
                process.kill()
                exit_status = "killed after 60 s"

    answered = [k for k, (_, status, _) in outcomes.items() if status == 200]
    lost = args.requests - len(answered)
    mixed = [k for k in answered if not same_answer(outcomes[k][2], references[plan[k][0]])]
    latencies = np.array([outcomes[k][0] for k in answered]) * 1e3
    server_ms = [outcomes[k][2]["timing_ms"]["total"] for k in answered]
    with_pick = sum(r["status"] == "ok" for r in references.values())
    by_mode = {mode: [outcomes[k][0] * 1e3 for k in answered if plan[k][1] == mode] for mode in MODES}
    stopped = "".join(log).strip().splitlines()[-1] if log else ""
    table = "\n".join([
        "| measure | value |", "|---|---|",
        f"| requests sent / answered 200 / lost | {args.requests} / {len(answered)} / {lost} |",
        f"| answers mixed up (another scan's picks, or not the reference's) | {len(mixed)} |",
        f"| latency p50 / p90 / p99 / max, ms | {np.percentile(latencies, 50):.0f} / "
        f"{np.percentile(latencies, 90):.0f} / {np.percentile(latencies, 99):.0f} / {latencies.max():.0f} |",
        f"| server's time per scan (record's timing_ms.total), median ms | {statistics.median(server_ms):.0f} |",
        f"| one client alone: latency, and its part outside locate (HTTP, JSON, reading the scan), median ms | "
        f"{statistics.median(a for a, _ in alone_ms):.0f}, {statistics.median(a - t for a, t in alone_ms):.1f} |",
        f"| throughput, scans per second ({args.clients} clients, one worker) | {len(answered) / wall_s:.2f} |",
        *(f"| latency p50 sent {mode}, ms | {statistics.median(v):.0f} |" for mode, v in by_mode.items() if v),
        f"| reference answers with a pick the gripper can make | {with_pick} / {len(scenes)} |",
        f"| SIGTERM: exit status, last log line | {exit_status}, `{stopped}` |",
    ])
    print(table)
    write_report(args.out, "Load test of the pick server", [
        f"`binpick serve` on 127.0.0.1 with the 5-degree bolt database ({len(database)} templates), a suction cup "
        f"of radius {GRIPPER.radius_mm:g} mm and the scenes' bin; {args.scans} scans of the `rim` scene set "
        f"(15 bolts, 200 x 200 px, seed {args.seed} on), {args.requests} requests from {args.clients} client threads "
        "at once (httpx), the scans in turn, sent in turn by path, as base64 JSON and as multipart. Every answer is "
        "compared with the scan's reference answer, asked alone before the run. The server locates one scan at a "
        "time (one Locator), so latency is about the clients' count times the time per scan.",
        machine_line() + f" Load average over the run's last minute: {os.getloadavg()[0]:.1f} (the machine is shared).",
        table], " ".join(sys.argv))
    return 0 if lost == 0 and not mixed and exit_status == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
