"""Scans in parallel processes and pinned thread pools (issue 11, item 4).

``binpick locate --workers N`` must write the lines one worker writes, in input order,
error records included; a worker that dies takes only its own scan's record with it;
the thread pools are pinned to one thread and given back.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from registration.batch import WorkerSetup, locate_in_worker, parallel_records
from registration.cli import main
from registration.threads import max_workers, pin_threads, pinned_threads, restore_threads, thread_limits

from helpers import simulated_workspace

# The scan the dying job kills its worker process on.
DEADLY_SCAN = "pile0001.png"


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Three small simulated scans (seeds 21-23, 8 bolts) and a 10-degree bolt database."""
    return simulated_workspace(tmp_path_factory.mktemp("workers"), count=3, parts=8, seed=21)


def lines_without_timing(path: Path) -> list[str]:
    """The results file's lines, each without its ``timing_ms`` (the one field that may differ between runs)."""
    lines = []
    for line in path.read_text().splitlines():
        record = json.loads(line)
        assert "timing_ms" in record
        del record["timing_ms"]
        lines.append(json.dumps(record))
    return lines


def test_two_workers_write_the_lines_one_worker_writes_in_input_order(work, tmp_path):
    scans = sorted(str(p) for p in (work / "scans").glob("pile*.png"))
    missing = str(tmp_path / "missing.png")  # a scan that cannot be read: its own error record, in its place
    named = [scans[2], missing, scans[0], scans[1]]
    outputs = {}
    for workers in (1, 2):
        outputs[workers] = tmp_path / f"w{workers}.jsonl"
        result = CliRunner().invoke(main, ["locate", *named, "--db", str(work / "db.npz"), "-o",
                                           str(outputs[workers]), "--workers", str(workers)])
        assert result.exit_code == 1, result.output  # one scan failed
        assert "2 with a pick" in result.output or "3 with a pick" in result.output
    one, two = lines_without_timing(outputs[1]), lines_without_timing(outputs[2])
    assert one == two
    records = [json.loads(line) for line in two]
    assert [r["scan"] for r in records] == named
    assert records[1]["status"] == "error" and missing in records[1]["error"]
    assert sum(r["status"] == "ok" for r in records) >= 2 and all(r["picks"] for r in records if r["status"] == "ok")


@pytest.mark.parametrize("value", ["0", "-1", str(max_workers() + 1), "two"])
def test_a_bad_worker_count_is_one_line(work, tmp_path, value):
    result = CliRunner().invoke(main, ["locate", str(work / "scans"), "--db", str(work / "db.npz"), "-o",
                                       str(tmp_path / "r.jsonl"), "--workers", value])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("binpick: error: ") and "'--workers'" in lines[0]
    assert value in lines[0]
    assert not (tmp_path / "r.jsonl").exists()


def dying_job(path: Path, calibration, overlay_dir) -> dict:
    """`locate_in_worker`, but the worker process dies on `DEADLY_SCAN` as a crash inside a library would."""
    if path.name == DEADLY_SCAN:
        os._exit(70)
    return locate_in_worker(path, calibration, overlay_dir)


def test_a_scan_that_kills_its_worker_is_its_own_error_record_and_the_batch_goes_on(work):
    from dataclasses import replace

    from database.store import TemplateDatabase
    from registration.locate import LocateConfig

    database = TemplateDatabase.load(work / "db.npz")
    config = replace(LocateConfig.for_database(database), check_ambiguity=False)
    scans = sorted((work / "scans").glob("pile*.png"))[:2]
    deadly, fine = scans[1], scans[0]
    assert deadly.name == DEADLY_SCAN
    records = list(parallel_records([deadly, fine], WorkerSetup(str(work / "db.npz"), config), 2, job=dying_job))
    assert [r["scan"] for r in records] == [str(deadly), str(fine)]
    assert records[0]["status"] == "error" and records[0]["error"] == (
        f"{deadly}: the process locating it died (a crash inside a library, or killed for lack of memory)")
    assert records[1]["status"] == "ok" and records[1]["picks"]  # in the pool when it broke, located again


def test_pinned_threads_pins_every_pool_and_gives_the_counts_back():
    before = pin_threads(2)  # a known start, whatever the tests before left
    try:
        assert thread_limits().opencv == 2 and thread_limits().open3d == 2
        with pinned_threads() as found:
            inside = thread_limits()
            assert found.opencv == 2 and found.open3d == 2
        after = thread_limits()
    finally:
        restore_threads(before)
    assert len(inside.native) >= 2  # numpy's and scipy's OpenBLAS at least
    assert all(n == 1 for _, n in inside.native) and inside.opencv == 1 and inside.open3d == 1
    assert all(n == 2 for _, n in after.native) and after.opencv == 2 and after.open3d == 2


def test_locate_pins_its_process_to_the_threads_asked(work, tmp_path):
    before = pin_threads(2)
    try:
        result = CliRunner().invoke(main, ["locate", str(work / "scans" / "pile0000.png"), "--db",
                                           str(work / "db.npz"), "-o", str(tmp_path / "r.jsonl")])
        assert result.exit_code == 0, result.output
        pinned = thread_limits()
    finally:
        restore_threads(before)
    assert all(n == 1 for _, n in pinned.native) and pinned.opencv == 1 and pinned.open3d == 1


def test_more_than_one_worker_needs_a_database_file(work, tmp_path):
    from database.store import TemplateDatabase
    from registration.batch import locate_batch
    from registration.locate import Locator

    locator = Locator(TemplateDatabase.load(work / "db.npz"))
    locator.database.source = "<database>"  # as a database built in memory has
    with pytest.raises(ValueError, match="need a database loaded from a file"):
        locate_batch(sorted((work / "scans").glob("*.png")), locator, tmp_path / "r.jsonl", workers=2)
    assert not (tmp_path / "r.jsonl").exists()  # refused before the results file is opened
    with pytest.raises(ValueError, match="workers must be a whole number from 1 to"):
        locate_batch([], locator, tmp_path / "r.jsonl", workers=0)


def test_a_worker_that_cannot_start_ends_the_batch_with_the_cause(work, tmp_path):
    from database.store import TemplateDatabase
    from registration.batch import WorkerStartError
    from registration.locate import LocateConfig

    config = LocateConfig.for_database(TemplateDatabase.load(work / "db.npz"))
    gone = tmp_path / "gone.npz"  # as a database file removed after the batch began
    scans = sorted((work / "scans").glob("pile*.png"))[:2]
    with pytest.raises(WorkerStartError, match=f"a worker process could not start: {gone}: database file not found"):
        list(parallel_records(scans, WorkerSetup(str(gone), config), 2))


def test_workers_whose_search_indexes_do_not_fit_together_are_refused(work, tmp_path):
    from dataclasses import replace

    from database.store import DatabaseError, TemplateDatabase
    from registration.batch import locate_batch
    from registration.locate import LocateConfig, Locator
    from registration.rough import search_block_bytes

    database = TemplateDatabase.load(work / "db.npz")
    config = LocateConfig.for_database(database)
    need = database.search_bytes(config.rough.coarse_factor) + search_block_bytes()
    config = replace(config, rough=replace(config.rough, memory_limit_bytes=int(1.5 * need)))  # room for one
    locator = Locator(database, config)
    scans = sorted((work / "scans").glob("pile*.png"))[:2]
    with pytest.raises(DatabaseError, match="2 worker processes, each with its own search index: .* use fewer"):
        locate_batch(scans, locator, tmp_path / "r.jsonl", workers=2)
    assert not (tmp_path / "r.jsonl").exists()


def test_the_pick_servers_worker_locates_with_pinned_pools(work):
    import asyncio

    import httpx

    from database.store import TemplateDatabase
    from registration.locate import Locator
    from registration.serve import ServeSettings, create_app

    app = create_app(Locator(TemplateDatabase.load(work / "db.npz")), ServeSettings(threads=1))

    async def ask() -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://binpick") as client:
            return await client.post("/locate", json={"scan": str(work / "scans" / "pile0000.png")})
    before = pin_threads(2)
    try:
        answer = asyncio.run(ask())
        pinned = thread_limits()
    finally:
        restore_threads(before)
    assert answer.status_code == 200 and answer.json()["status"] == "ok"
    assert all(n == 1 for _, n in pinned.native) and pinned.opencv == 1 and pinned.open3d == 1
