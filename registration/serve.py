"""The pick server: `binpick serve` loads the database once and answers a robot's requests over HTTP.

    POST /locate   a scan in, the same JSON record as a line of `binpick locate` out
    GET  /health   {"status": "ok", ...} once the database is loaded
    GET  /version  binpick's version, the database's part and checksum, the gripper
    TCP line relay (``--line-port``): a scan's path in, ``OK X Y Z A B C CLEARANCE`` out

A scan is sent in one of three forms:

- JSON ``{"scan": "/path/on/the/server.png"}``, with ``"calibration"`` (a path, or the
  calibration object) where it is not the JSON beside the scan;
- JSON ``{"data": "<base64 of the file>", "format": "png", "calibration": {...}}``
  (``"name"`` names it in the answer; any format `read_scan` reads);
- multipart/form-data with a file field ``scan`` and a field (or file) ``calibration``.

``"timeout_s"`` (JSON key or form field) may shorten the server's budget for one request.

Built on FastAPI (Starlette) served by uvicorn; any HTTP client talks to it (the tests
use httpx). Scans are located one at a time on one worker thread, since a `Locator`
is not thread-safe; requests wait their turn. That thread pins the thread pools
(`registration.threads.pin_threads`, one thread by default: ``ServeSettings.threads``).
Answers:

- 200: ``status`` ``ok`` or ``no_candidate``;
- 400 bad request (corrupt image, wrong or missing calibration, bad JSON), 404 unknown
  file, 413 body over ``--max-body-mb``, 415 unknown content type: ``status`` ``error``
  with the message; the server goes on serving;
- 504: the answer took longer than the budget (``--timeout-s``); a scan still waiting
  for its turn is dropped, one already being located finishes unseen;
- 500: a bug, logged with its traceback; the server goes on.

Ctrl-C or SIGTERM end it cleanly: requests in flight are answered, then it logs a
line and exits with status 0.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import json
import logging
import signal
import socket
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path

import click

from database.store import DatabaseError
from scanner.calibration import Calibration, CalibrationError
from scanner.io import SCAN_SUFFIXES, read_scan
from scanner.scan import ScanError

from .batch import result_record
from .locate import Locator
from .threads import DEFAULT_THREADS, pin_threads

log = logging.getLogger("binpick.serve")

BAD_INPUT = (ScanError, CalibrationError, DatabaseError, ValueError)
MAX_LINE_BYTES = 4096  # the line relay's longest request line


@dataclass(frozen=True)
class ServeSettings:
    """How the server answers.

    Attributes
    ----------
    timeout_s : float
        Budget of one request, from its arrival to its answer.
    max_body_bytes : int
        Larger request bodies are refused (413).
    database, database_sha256 : str
        The database file and the SHA-256 of its bytes, for /version.
    line_host, line_port : str, int or None
        Where the line relay listens (`serve_lines`); None: no relay (0: a free port).
    threads : int
        Threads of the pools a scan is located with (`registration.threads.pin_threads`).
    """

    timeout_s: float = 10.0
    max_body_bytes: int = 32 * 2**20
    database: str = ""
    database_sha256: str = ""
    line_host: str = "127.0.0.1"
    line_port: int | None = None
    threads: int = DEFAULT_THREADS


class RequestError(Exception):
    """A request the server refuses: an HTTP status and a message for the record."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass
class ScanRequest:
    """One scan to locate: a path on the server, or a file's bytes with its suffix."""

    name: str
    path: Path | None = None
    data: bytes | None = None
    suffix: str = ".png"
    calibration: Calibration | str | None = None
    timeout_s: float | None = None


def read_request_scan(request: ScanRequest):
    """The `Scan` of a request (bytes are written to a temporary folder and read as a file is)."""
    if request.path is not None:
        if not request.path.is_file():
            raise RequestError(404, f"{request.path}: file not found on the server")
        return read_scan(request.path, request.calibration)
    if request.calibration is None and request.suffix in (".png", ".tif", ".tiff"):
        raise CalibrationError(f"{request.name}: a range image needs its calibration (\"calibration\")")
    with tempfile.TemporaryDirectory(prefix="binpick-serve-") as folder:
        path = Path(folder) / f"scan{request.suffix}"
        path.write_bytes(request.data)
        try:
            scan = read_scan(path, request.calibration)
        except (ScanError, CalibrationError) as exc:  # named by the request, not the temporary file
            raise type(exc)(str(exc).replace(str(path), request.name)) from None
    scan.source = request.name
    return scan


def locate_record(locator: Locator, request: ScanRequest) -> tuple[int, dict]:
    """HTTP status and result record of one request (run on the worker thread)."""
    try:
        result = locator.locate(read_request_scan(request))
        return 200, result_record(request.name, result)
    except RequestError as exc:
        return exc.status, result_record(request.name, None, str(exc))
    except BAD_INPUT as exc:
        return 400, result_record(request.name, None, " ".join(str(exc).split()))


# --------------------------------------------------------------------------- parsing requests
def parse_calibration(value, name: str) -> Calibration | str | None:
    """A request's calibration: None, a path on the server, or the calibration object (or its JSON text)."""
    if value is None or isinstance(value, Calibration):
        return value
    if isinstance(value, str):
        text = value.strip()
        if not text.startswith("{"):
            return text
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RequestError(400, f"{name}: the calibration is not valid JSON ({exc})") from None
    return Calibration.from_dict(value, source=f"{name}: calibration")


def parse_timeout(value, name: str) -> float | None:
    if value is None:
        return None
    try:
        timeout = float(value)
    except (TypeError, ValueError):
        timeout = float("nan")
    if not timeout > 0:
        raise RequestError(400, f"{name}: timeout_s must be a positive number of seconds, got {value!r}")
    return timeout


def parse_suffix(value, name: str) -> str:
    suffix = "." + str(value or "png").lower().lstrip(".")
    if suffix not in SCAN_SUFFIXES:
        raise RequestError(400, f"{name}: unknown scan format {suffix!r}; expected one of {', '.join(SCAN_SUFFIXES)}")
    return suffix


def request_from_json(payload) -> ScanRequest:
    """A `ScanRequest` from the JSON body's object (see the module's description)."""
    if not isinstance(payload, dict):
        raise RequestError(400, "the body is a JSON object with \"scan\" (a path) or \"data\" (base64)")
    known = {"scan", "data", "format", "name", "calibration", "timeout_s"}
    unknown = sorted(set(payload) - known)
    if unknown:
        raise RequestError(400, f"unknown field {unknown[0]!r}; known: {', '.join(sorted(known))}")
    if ("scan" in payload) == ("data" in payload):
        raise RequestError(400, "give either \"scan\" (a path on the server) or \"data\" (the file, base64)")
    if "scan" in payload:
        if not isinstance(payload["scan"], str) or not payload["scan"]:
            raise RequestError(400, f"\"scan\" must be a path, got {payload['scan']!r}")
        name = payload.get("name") or payload["scan"]
        return ScanRequest(str(name), path=Path(payload["scan"]),
                           calibration=parse_calibration(payload.get("calibration"), str(name)),
                           timeout_s=parse_timeout(payload.get("timeout_s"), str(name)))
    suffix = parse_suffix(payload.get("format"), "data")
    name = str(payload.get("name") or f"upload{suffix}")
    try:
        data = base64.b64decode(payload["data"], validate=True)
    except (binascii.Error, TypeError, ValueError):
        raise RequestError(400, f"{name}: \"data\" is not base64") from None
    return ScanRequest(name, data=data, suffix=suffix, calibration=parse_calibration(payload.get("calibration"), name),
                       timeout_s=parse_timeout(payload.get("timeout_s"), name))


async def request_from_form(request, max_bytes: int) -> ScanRequest:
    """A `ScanRequest` from a multipart form: a file ``scan``, a field or file ``calibration``."""
    form = await request.form(max_part_size=max_bytes)
    upload = form.get("scan")
    if upload is None or isinstance(upload, str):
        raise RequestError(400, "the form needs a file field \"scan\"")
    filename = upload.filename or "upload.png"
    suffix = parse_suffix(form.get("format") or Path(filename).suffix or "png", filename)
    calibration = form.get("calibration")
    if calibration is not None and not isinstance(calibration, str):
        calibration = (await calibration.read()).decode("utf-8", errors="replace")
        if not calibration.strip().startswith("{"):
            raise RequestError(400, f"{filename}: the calibration file is not a JSON object")
    return ScanRequest(str(form.get("name") or filename), data=await upload.read(), suffix=suffix,
                       calibration=parse_calibration(calibration, filename),
                       timeout_s=parse_timeout(form.get("timeout_s"), filename))


# --------------------------------------------------------------------------- the application
class BodyTooLarge(Exception):
    """A request body past the server's limit."""


class BodyLimit:
    """ASGI middleware: refuse a body over `max_bytes`, by its Content-Length or as it streams in."""

    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes:
            from starlette.responses import JSONResponse

            return await JSONResponse(too_large(self.max_bytes), status_code=413)(scope, receive, send)
        received = 0

        async def limited():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge()
            return message
        return await self.app(scope, limited, send)


def too_large(max_bytes: int) -> dict:
    return result_record("<request>", None, f"the request body is over the server's limit of {max_bytes} bytes "
                                            "(binpick serve --max-body-mb)")


def create_app(locator: Locator, settings: ServeSettings | None = None):
    """The FastAPI application around one `Locator` (one worker thread locates, in turn); with
    `settings.line_port`, the line relay too (`serve_lines`), started and stopped with it."""
    from fastapi import FastAPI
    from fastapi.responses import JSONResponse

    settings = settings or ServeSettings()
    worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="binpick-locate",
                                initializer=pin_threads, initargs=(settings.threads,))
    counts = {"answered": 0, "errors": 0, "timeouts": 0}

    async def answer(parse) -> tuple[int, dict]:
        """Status and record of one request: `parse` gives its `ScanRequest`, the worker locates it in the budget."""
        started = time.perf_counter()
        name = "<request>"
        try:
            scan_request = await parse()
            name = scan_request.name
            budget = min(scan_request.timeout_s or settings.timeout_s, settings.timeout_s)
            job = asyncio.get_running_loop().run_in_executor(worker, locate_record, locator, scan_request)
            try:
                status, record = await asyncio.wait_for(job, timeout=budget)
            except asyncio.TimeoutError:
                counts["timeouts"] += 1
                status, record = 504, result_record(name, None, f"{name}: no answer within the budget of "
                                                                f"{budget:g} s (binpick serve --timeout-s)")
        except RequestError as exc:
            status, record = exc.status, result_record(name, None, str(exc))
        except BAD_INPUT as exc:
            status, record = 400, result_record(name, None, " ".join(str(exc).split()))
        except (BodyTooLarge, asyncio.CancelledError):
            raise
        except Exception as exc:  # a bug: answered and logged, and the server goes on
            log.exception("%s: unexpected error", name)
            status, record = 500, result_record(name, None, f"{name}: internal error ({type(exc).__name__}: {exc})")
        counts["answered"] += 1
        counts["errors"] += status != 200
        log.info("%s: %d %s in %.0f ms", name, status, record["status"], (time.perf_counter() - started) * 1e3)
        return status, record

    @asynccontextmanager
    async def lifespan(app):
        relay = None
        if settings.line_port is not None:
            relay = await asyncio.start_server(lambda reader, writer: serve_lines(reader, writer, answer),
                                               settings.line_host, settings.line_port, limit=MAX_LINE_BYTES)
            host, port = relay.sockets[0].getsockname()[:2]
            click.echo(f"binpick serve: line relay on tcp://{host}:{port}", err=True)
        yield
        if relay is not None:
            relay.close()
        worker.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="binpick", version=binpick_version(), lifespan=lifespan,
                  summary="The pose and grasp of the next part to pick, from a laser range scan of the bin.")
    app.state.counts = counts

    @app.exception_handler(BodyTooLarge)
    async def body_too_large(request, exc):
        return JSONResponse(too_large(settings.max_body_bytes), status_code=413)

    @app.get("/health")
    async def health() -> dict:
        """Whether the server is up and what it serves."""
        return {"status": "ok", "part": locator.database.header.get("part"), "templates": len(locator.database),
                "gripper": locator.config.gripper.to_dict() if locator.config.gripper else None, **counts}

    @app.get("/version")
    async def version() -> dict:
        """binpick's version and the database's identity."""
        header = locator.database.header
        return {"binpick": binpick_version(), "database": settings.database, "part": header.get("part"),
                "templates": len(locator.database), "database_sha256": settings.database_sha256,
                "mesh_sha256": header.get("mesh_sha256"),
                "gripper": locator.config.gripper.to_dict() if locator.config.gripper else None}

    async def locate(request):
        """Locate the parts in one scan; the answer is the record of a `binpick locate` line."""
        status, record = await answer(lambda: parse_request(request, settings.max_body_bytes))
        return JSONResponse(record, status_code=status)

    app.add_route("/locate", locate, methods=["POST"])  # a Starlette route: the request as it came
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    return app


# --------------------------------------------------------------------------- the line relay
async def serve_lines(reader, writer, answer) -> None:
    """One TCP client of the line relay: a line in (the path of a scan on the server), a line out.

    ``OK X Y Z A B C CLEARANCE`` (the tool frame's KUKA X Y Z in mm, A B C in degrees,
    and the clearance in mm; without a gripper the part's frame and no clearance),
    ``NONE reason`` when nothing can be picked, ``ERROR status message`` for a bad
    request. For controllers that speak TCP strings but not HTTP (KUKA.Ethernet KRL).
    """
    try:
        while True:
            try:
                line = await reader.readline()
            except ValueError:  # longer than MAX_LINE_BYTES
                writer.write(b"ERROR 413 the line is too long\r\n")
                break
            if not line:
                break
            text = line.decode("utf-8", errors="replace").strip()
            if not text:
                continue
            path = text.split(maxsplit=1)[1] if text.upper().startswith("LOCATE ") else text

            async def parse(path=path) -> ScanRequest:
                return ScanRequest(path, path=Path(path))
            status, record = await answer(parse)
            writer.write((line_answer(status, record) + "\r\n").encode())
            await writer.drain()
    except ConnectionError:
        pass
    finally:
        writer.close()


def line_answer(status: int, record: dict) -> str:
    """The line relay's answer to one record (see `serve_lines`)."""
    if status != 200:
        return f"ERROR {status} {record['error']}"
    if not record["picks"]:
        unreachable = record.get("unreachable")
        return "NONE " + (unreachable[0]["reason"] if unreachable else "nothing to pick")
    pick = record["picks"][0]
    frame = pick.get("grasp") or pick
    values = [*frame["xyz_mm"], *frame["kuka_abc_deg"]] + ([frame["clearance_mm"]] if "clearance_mm" in frame else [])
    return "OK " + " ".join(f"{v:.3f}" for v in values)


async def parse_request(request, max_bytes: int) -> ScanRequest:
    """The `ScanRequest` of a POST /locate, by its content type."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind == "application/json":
        body = await request.body()
        try:
            payload = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RequestError(400, f"the body is not valid JSON ({exc})") from None
        return request_from_json(payload)
    if kind == "multipart/form-data":
        return await request_from_form(request, max_bytes)
    raise RequestError(415, f"content type {kind or '(none)'!r}: send application/json or multipart/form-data")


def binpick_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("binpick")
    except PackageNotFoundError:
        return "unknown"


# --------------------------------------------------------------------------- running it
class GracefulServer:
    """uvicorn's server, ending on SIGINT or SIGTERM with status 0 and a log line instead of re-raising the signal."""

    def __init__(self, app, sock: socket.socket):
        import uvicorn

        class Server(uvicorn.Server):
            stopped_by = None

            def handle_exit(self, sig, frame):
                self.stopped_by = signal.Signals(sig).name
                if self.should_exit and sig == signal.SIGINT:
                    self.force_exit = True  # a second Ctrl-C: do not wait for requests in flight
                self.should_exit = True

        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on",
                                timeout_graceful_shutdown=30)
        self.server = Server(config)
        self.sock = sock

    def run(self) -> str | None:
        """Serve until a signal; return its name."""
        self.server.run(sockets=[self.sock])
        return self.server.stopped_by


def listening_socket(host: str, port: int) -> socket.socket:
    """A bound, listening TCP socket (port 0: a free one)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ValueError(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


@click.command()
@click.option("--db", "db_path", required=True, type=click.Path(dir_okay=False), help="Database built by build-db.")
@click.option("--gripper", "gripper_path", type=click.Path(dir_okay=False),
              help="Gripper JSON: every pick gains a grasp, and a part it cannot reach is no pick.")
@click.option("--pick-points", "pick_points_path", type=click.Path(dir_okay=False),
              help="Pick points JSON in the model frame, with --gripper (default: derived from the mesh).")
@click.option("--bin", "bin_path", type=click.Path(dir_okay=False), help="Bin JSON (DESIGN.md).")
@click.option("--picks", default=1, show_default=True, type=click.IntRange(min=1), help="Picks per scan at most.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=8765, show_default=True, type=click.IntRange(0, 65535),
              help="Port to listen on (0: a free one, printed).")
@click.option("--timeout-s", default=10.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Budget of one request; a later answer is an error (504).")
@click.option("--max-body-mb", default=32.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Larger request bodies are refused (413).")
@click.option("--line-port", type=click.IntRange(0, 65535),
              help="Also answer one text line per scan on this TCP port (0: a free one), for controllers "
                   "without HTTP: a scan's path in, 'OK X Y Z A B C CLEARANCE', 'NONE reason' or 'ERROR ...' out.")
def serve(db_path, gripper_path, pick_points_path, bin_path, picks, host, port, timeout_s, max_body_mb, line_port):
    """Answer robots' requests for the next pick over HTTP (POST /locate, GET /health, GET /version).

    Ctrl-C or SIGTERM end it (exit status 0).
    """
    from dataclasses import replace

    from database.store import TemplateDatabase

    from .grasp import cell_settings, database_pick_points
    from .locate import LocateConfig

    database = TemplateDatabase.load(db_path)
    config = replace(LocateConfig.for_database(database), max_picks=picks,
                     **cell_settings(gripper_path, pick_points_path, bin_path))
    if config.gripper is not None and config.pick_points is None:
        database_pick_points(database, config.gripper)  # a part the rule finds no pick point on: said now
    locator = Locator(database, config)
    settings = ServeSettings(timeout_s=timeout_s, max_body_bytes=int(max_body_mb * 2**20), database=str(db_path),
                             database_sha256=hashlib.sha256(Path(db_path).read_bytes()).hexdigest(),
                             line_host=host, line_port=line_port)
    sock = listening_socket(host, port)
    bound = sock.getsockname()
    url_host = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
    logging.getLogger("binpick").setLevel(logging.INFO)
    click.echo(f"binpick serve: listening on http://{url_host}:{bound[1]} ({database.header.get('part')}, "
               f"{len(database)} templates); Ctrl-C or SIGTERM to stop", err=True)
    stopped_by = GracefulServer(create_app(locator, settings), sock).run()
    click.echo(f"binpick serve: stopped by {stopped_by or 'the server'}", err=True)
