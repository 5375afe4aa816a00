"""The writing discipline: atomic replacement, inputs refused as outputs, errors that name the path."""

import os

import pytest

from scanner.files import OutputError, atomic_output, refuse_inputs_as_outputs, write_text_atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_output(path, "w") as handle:
            handle.write("half a ne")
            raise RuntimeError("killed")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.jsonl"]


def test_a_whole_write_replaces_the_file(tmp_path):
    path = tmp_path / "deep" / "db.npz"
    with atomic_output(path) as handle:
        handle.write(b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert write_text_atomic(path, "x").read_text() == "x"


def test_an_output_that_is_an_input_is_refused_by_any_spelling(tmp_path):
    scan = tmp_path / "s.png"
    scan.write_bytes(b"png")
    link = tmp_path / "link.png"
    os.symlink(scan, link)
    with pytest.raises(ValueError, match="the output is also an input"):
        refuse_inputs_as_outputs([tmp_path / "new.jsonl", link], [scan, None])
    refuse_inputs_as_outputs([tmp_path / "new.jsonl", None], [scan])  # a new file is no input


def test_unwritable_places_are_named(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OutputError, match="file/out.json: cannot write"):
        write_text_atomic(blocker / "out.json", "{}")
    with pytest.raises(OutputError, match="is a folder"):
        write_text_atomic(tmp_path, "{}")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_is_an_output_error(tmp_path):
    # a device is written to, not replaced by a regular file (as root, a rename would replace it)
    with pytest.raises(OutputError, match="/dev/full: cannot write"):
        write_text_atomic("/dev/full", "x" * 10)
    assert not os.path.isfile("/dev/full")


def test_a_written_file_has_the_usual_permissions(tmp_path):
    path = write_text_atomic(tmp_path / "out.json", "{}")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
def test_atomic_path_renames_what_a_library_wrote_by_name(tmp_path):
    from scanner.files import atomic_path

    target = tmp_path / "cloud.ply"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as temporary:
            assert temporary.parent == tmp_path and temporary.suffix == ".ply"
            temporary.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply"]
    with atomic_path(target) as temporary:
        temporary.write_text("new")
    assert target.read_text() == "new"
    with pytest.raises(OutputError, match="nothing was written"):
        with atomic_path(target):
            pass
    assert target.read_text() == "new"


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_only_regular_files_are_inputs(tmp_path):
    from scanner.files import require_regular_file

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="pipe: is a FIFO, not a regular file"):
        require_regular_file(fifo, "scan")
    with pytest.raises(ValueError, match="is a folder, not a scan"):
        require_regular_file(tmp_path, "scan")
    with pytest.raises(FileNotFoundError, match="nowhere: scan not found"):
        require_regular_file(tmp_path / "nowhere", "scan")
    (tmp_path / "ok").write_text("x")
    assert require_regular_file(tmp_path / "ok") == tmp_path / "ok"


def test_json_lines_are_whole_and_a_second_writer_is_refused(tmp_path):
    from scanner.files import JsonLinesWriter, read_json_lines

    path = tmp_path / "r.jsonl"
    path.write_text("old results\n")
    with JsonLinesWriter(path) as writer:
        assert path.read_text() == ""  # emptied once the lock is held
        writer.write({"scan": "a"})
        with pytest.raises(OutputError, match="another binpick run"):
            JsonLinesWriter(path)
        writer.write({"scan": "b"})
    assert read_json_lines(path) == ([{"scan": "a"}, {"scan": "b"}], None)
    path.write_text('{"scan": "a"}\n[1]\n')
    with pytest.raises(ValueError, match="line 2 is not a JSON object"):
        read_json_lines(path)


def test_a_file_written_by_name_has_the_usual_permissions_too(tmp_path):
    from scanner.files import atomic_path

    with atomic_path(tmp_path / "cloud.ply") as temporary:
        temporary.write_text("ply\n")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "cloud.ply").stat().st_mode & 0o777 == 0o666 & ~mask
