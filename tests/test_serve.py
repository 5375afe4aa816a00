"""The pick server: a real `binpick serve` on a free loopback port, asked by a real HTTP client (httpx)."""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from database.build import DatabaseConfig, build_database
from registration.grasp import ParallelJaw
from scanner.calibration import Calibration
from scanner.pile import Bin
from scanner.scene import SceneConfig, scan_pile

ROOT = Path(__file__).resolve().parents[1]
CALIBRATION = Calibration(number_of_profiles=100, width_px=100)  # 50 x 50 mm: tiny scans
BIN = Bin((25.0, 25.0), (40.0, 40.0))
JAWS = ParallelJaw(opening_mm=16.0, finger_mm=(3.0, 8.0, 12.0))
MAX_BODY_MB = 0.25
STARTUP_S = 120.0


def lying(x: float, y: float) -> np.ndarray:
    """A bolt on a flat of its head, axis along x."""
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    pose[:3, 3] = (x, y, BIN.floor_z_mm + 6.5)
    return pose


class Server:
    """`binpick serve` in its own process; its log read as it comes."""

    def __init__(self, args: list[str]):
        self.process = subprocess.Popen([sys.executable, "-m", "registration.cli", "serve", *args],
                                        cwd=ROOT, env=os.environ.copy(), stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)
        self.log: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.url = None

    def wait_ready(self) -> "Server":
        """Wait for the line that says where it listens."""
        deadline = time.monotonic() + STARTUP_S
        while not any("listening on" in line for line in self.log):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.process.kill()
                raise RuntimeError("binpick serve did not start:\n" + "".join(self.log))
            time.sleep(0.05)
        self.url = re.search(r"http://\S+", next(line for line in self.log if "listening on" in line)).group(0)
        return self

    def _read(self) -> None:
        for line in self.process.stderr:
            self.log.append(line)

    def stop(self, sig=signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            return self.process.wait(timeout)
        finally:
            if self.process.poll() is None:
                self.process.kill()
            self.reader.join(5)


@pytest.fixture(scope="module")
def cell(tmp_path_factory, bolt):
    """A small database, a gripper, three tiny scans of one lying bolt each (at known places)."""
    folder = tmp_path_factory.mktemp("serve")
    database = build_database(bolt.mesh, CALIBRATION, DatabaseConfig(step_deg=15.0, symmetry=bolt.symmetry),
                              part_name=bolt.name)
    database.save(folder / "bolt.npz")
    JAWS.save(folder / "jaws.json")
    scans = {}
    for k, (x, y) in enumerate([(22.0, 24.0), (27.0, 20.0), (24.0, 29.0)]):
        pose = lying(x, y)
        scene = scan_pile(bolt, np.array([pose]), SceneConfig(bin=BIN, calibration=CALIBRATION), rng=k,
                          name=f"bolt{k}")
        scans[scene.write(folder)] = pose
    return folder, scans


@pytest.fixture(scope="module")
def server(cell):
    folder, _ = cell
    running = Server(["--db", str(folder / "bolt.npz"), "--gripper", str(folder / "jaws.json"), "--port", "0",
                      "--timeout-s", "60", "--max-body-mb", str(MAX_BODY_MB), "--line-port", "0"]).wait_ready()
    yield running
    running.stop(signal.SIGKILL)


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as session:
        yield session


def assert_found(record: dict, pose: np.ndarray) -> None:
    """An ``ok`` record whose pick is the bolt at `pose`, with a grasp from above."""
    assert record["status"] == "ok" and record["error"] is None, record
    pick = record["picks"][0]
    assert np.linalg.norm(np.array(pick["xyz_mm"]) - pose[:3, 3]) < 0.5
    assert pick["grasp"]["approach"][2] < -np.cos(np.radians(30))
    assert set(record["timing_ms"]) >= {"segment", "ncc", "icp", "grasp", "total"}


def test_health_and_version(client):
    health = client.get("/health")
    assert health.status_code == 200
    assert health.json()["status"] == "ok" and health.json()["part"] == "M8x16"
    assert health.json()["gripper"] == JAWS.to_dict()
    version = client.get("/version").json()
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", version["binpick"]) and version["database"].endswith("bolt.npz")
    assert re.fullmatch(r"[0-9a-f]{64}", version["database_sha256"])


def test_a_scan_by_path_and_by_its_bytes_gives_the_record_of_a_locate_line(client, cell):
    _, scans = cell
    path, pose = next(iter(scans.items()))
    by_path = client.post("/locate", json={"scan": str(path)})
    assert by_path.status_code == 200
    record = by_path.json()
    assert record["scan"] == str(path)
    assert set(record) == {"scan", "status", "error", "picks", "timing_ms"}
    assert_found(record, pose)
    calibration = json.loads(path.with_suffix(".json").read_text())
    data = base64.b64encode(path.read_bytes()).decode()
    by_json = client.post("/locate", json={"data": data, "format": "png", "calibration": calibration,
                                           "name": "cell-1/next.png"}).json()
    by_form = client.post("/locate", files={"scan": ("next.png", path.read_bytes(), "image/png"),
                                            "calibration": ("next.json", json.dumps(calibration))}).json()
    assert by_json["scan"] == "cell-1/next.png" and by_form["scan"] == "next.png"
    for other in (by_json, by_form):  # the same scan: the same answer
        np.testing.assert_allclose(other["picks"][0]["pose"], record["picks"][0]["pose"], atol=1e-9)
        assert other["picks"][0]["grasp"] == record["picks"][0]["grasp"]


@pytest.mark.parametrize("request_kwargs, status, words", [
    (dict(json={"scan": "/no/such/scan.png"}), 404, "/no/such/scan.png: file not found"),
    (dict(json={"data": base64.b64encode(b"not a png at all").decode(), "format": "png",
                "calibration": CALIBRATION.to_dict()}), 400, "cannot decode the image"),
    (dict(json={"data": "%%%", "calibration": CALIBRATION.to_dict()}), 400, "not base64"),
    (dict(json={"data": "AAAA", "format": "gif"}), 400, "unknown scan format '.gif'"),
    (dict(json={"scan": "a.png", "data": "AAAA"}), 400, "either"),
    (dict(json={"scan": "a.png", "colour": 1}), 400, "unknown field 'colour'"),
    (dict(json=[1, 2]), 400, "JSON object"),
    (dict(content=b"{not json", headers={"content-type": "application/json"}), 400, "not valid JSON"),
    (dict(content=b"scan", headers={"content-type": "text/plain"}), 415, "content type 'text/plain'"),
    (dict(files={"calibration": ("c.json", "{}")}), 400, "file field \"scan\""),
    (dict(content=b"x" * int(MAX_BODY_MB * 2**20 + 10), headers={"content-type": "application/json"}),
     413, "over the server's limit"),
    # streamed without a length: refused once past the limit
    (dict(content=iter([b"x" * 65536] * int(MAX_BODY_MB * 16 + 2)), headers={"content-type": "application/json"}),
     413, "over the server's limit"),
])
def test_a_bad_request_gets_a_4xx_with_the_reason_and_the_server_goes_on(client, request_kwargs, status, words):
    answer = client.post("/locate", **request_kwargs)
    assert answer.status_code == status, answer.text
    assert answer.json()["status"] == "error" and words in answer.json()["error"]
    assert client.get("/health").status_code == 200


def test_a_wrong_calibration_is_refused(client, cell):
    _, scans = cell
    path = next(iter(scans))
    png = path.read_bytes()
    # the image's shape does not match, a key is missing, another pixel pitch than the database's
    wrong_shape = dict(CALIBRATION.to_dict(), number_of_profiles=120)
    missing = {k: v for k, v in CALIBRATION.to_dict().items() if k != "z_scale_mm"}
    other_pitch = dict(CALIBRATION.to_dict(), x_resolution_mm=0.25)
    for calibration, words in ((wrong_shape, "120"), (missing, "z_scale_mm"), (other_pitch, "x pitch")):
        answer = client.post("/locate", files={"scan": ("s.png", png), "calibration": json.dumps(calibration)})
        assert answer.status_code == 400 and words in answer.json()["error"], answer.text
    answer = client.post("/locate", json={"data": base64.b64encode(png).decode()})
    assert answer.status_code == 400 and "needs its calibration" in answer.json()["error"]


def test_a_request_over_its_budget_is_answered_with_an_error_not_dropped(client, cell):
    _, scans = cell
    path, pose = list(scans.items())[1]
    late = client.post("/locate", json={"scan": str(path), "timeout_s": 0.001})
    assert late.status_code == 504
    assert late.json()["status"] == "error" and "budget of 0.001 s" in late.json()["error"]
    assert_found(client.post("/locate", json={"scan": str(path)}).json(), pose)


def test_answers_from_clients_at_once_match_their_scans(client, cell, server):
    _, scans = cell
    items = list(scans.items())
    answers = {}

    def ask(k: int) -> None:
        path, _ = items[k % len(items)]
        with httpx.Client(base_url=server.url, timeout=60.0) as own:
            answers[k] = own.post("/locate", json={"scan": str(path)}).json()
    threads = [threading.Thread(target=ask, args=(k,)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert sorted(answers) == [0, 1, 2, 3]
    for k, record in answers.items():
        path, pose = items[k % len(items)]
        assert record["scan"] == str(path)
        assert_found(record, pose)


def test_serve_refuses_bad_options_in_one_line(cell):
    folder, _ = cell
    bad = subprocess.run([sys.executable, "-m", "registration.cli", "serve", "--db", str(folder / "bolt.npz"),
                          "--pick-points", str(folder / "jaws.json")], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "need a gripper" in bad.stderr


def test_the_line_relay_answers_one_line_per_scan(client, cell, server):
    _, scans = cell
    path, pose = list(scans.items())[2]
    relay = re.search(r"tcp://([\d.]+):(\d+)", "".join(server.log))
    assert relay, "".join(server.log)
    with socket.create_connection((relay.group(1), int(relay.group(2))), timeout=60) as connection:
        stream = connection.makefile("rw", encoding="utf-8", newline="\r\n")
        stream.write(f"LOCATE {path}\r\n/no/such.png\r\n")
        stream.flush()
        found, missing = stream.readline().split(), stream.readline()
    assert found[0] == "OK" and len(found) == 8
    grasp = client.post("/locate", json={"scan": str(path)}).json()["picks"][0]["grasp"]
    np.testing.assert_allclose([float(v) for v in found[1:]],
                               [*grasp["xyz_mm"], *grasp["kuka_abc_deg"], grasp["clearance_mm"]], atol=1e-3)
    assert np.linalg.norm(np.array([float(v) for v in found[1:4]]) - pose[:3, 3]) < 10.0
    assert missing.startswith("ERROR 404 /no/such.png: file not found")


def test_sigterm_and_ctrl_c_end_it_cleanly(cell, server, client):
    """Last: the module's server ends on SIGTERM; another, started for it, on Ctrl-C (SIGINT)."""
    folder, _ = cell
    assert server.stop(signal.SIGTERM) == 0
    assert "binpick serve: stopped by SIGTERM" in "".join(server.log)
    with pytest.raises(httpx.TransportError):
        client.get("/health")
    running = Server(["--db", str(folder / "bolt.npz"), "--port", "0"]).wait_ready()
    assert httpx.get(running.url + "/health", timeout=30).status_code == 200
    assert running.stop(signal.SIGINT) == 0
    assert "binpick serve: stopped by SIGINT" in "".join(running.log)
