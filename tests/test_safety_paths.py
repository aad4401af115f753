"""No path, concurrent run or odd file may destroy or silently change a log (issue 15, cases 1, 2 and 10).

Every file pedlog writes (the output log, the .rrd, the summary JSON, exports) follows one rule (pedlog.paths):
never an input or another output of the same run, through hard links and symlinks; never a FIFO, socket or device;
an existing file only with --force; never into a missing folder; all refused before any work. A run holds a lock on
each output's name (`.NAME.pedlog-lock`) from before any work to its end, and writes under a temporary name of its own
(`.NAME.<pid>-<random>.pedlog-tmp`), so a second run on the same name refuses in one line and changes nothing; a
temporary file is removed as stale only when its run's locks are free. An input that is a FIFO or device is refused
before it is opened (opening a FIFO would block).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from pedlog.cli import main
from pedlog.errors import InputError, OutputError
from pedlog.io.sink import OutputLog
from pedlog.paths import (
    LOCK_SUFFIX,
    TEMP_SUFFIX,
    TempFile,
    check_input_path,
    check_outputs,
    hold_outputs,
    lock_path_for,
    new_temp_path,
    remove_leftovers,
    temp_paths_for,
    write_atomic,
)
from pedlog.review.exports import export_log
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

pytestmark = pytest.mark.usefixtures("shipped_model")

W, H = 320, 240
CAM = CameraModel(W, H, 260.0, 260.0, 159.5, 119.5, "plumb_bob", (0.0,) * 5, "cam_optical")
TF = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))
LONG_FRAMES = 300  # seconds of work: the first of two runs is stopped mid-way, long before it could finish
RUN_S = 300.0  # the deadline for a run that should end (a busy machine); reaching it fails the test
REFUSE_S = 120.0  # the deadline for a run that should refuse at once


def sha(path: Path) -> str:
    """Return a file's sha256."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def patterns(n: int) -> Iterator[np.ndarray]:
    """Yield n 320x240 RGB frames (eight patterns in turn)."""
    y, x = np.mgrid[:H, :W]
    pats = [np.stack([x % 256, y % 256, (x + y + 7 * i) % 256], -1).astype(np.uint8) for i in range(8)]
    return (pats[i % len(pats)] for i in range(n))


@pytest.fixture
def log(tmp_path: Path) -> Path:
    """A three-frame ROS 2 JPEG log in its own folder (the tests' outputs go beside it)."""
    path = tmp_path / "in.mcap"
    write_ros2(path, patterns(3), CAM, encoding="jpeg", tf_static=TF)
    return path


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ROS 2 JPEG log long enough that a run on it is still writing when a second run starts."""
    path = tmp_path_factory.mktemp("long") / "long.mcap"
    write_ros2(path, patterns(LONG_FRAMES), CAM, encoding="jpeg", tf_static=TF)
    return path


def pedlog(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Run the CLI in this process; return the exit status and stderr."""
    rc = main(args)
    return rc, capsys.readouterr().err


def temps(folder: Path) -> list[str]:
    """Return the names of pedlog's temporary and lock files in a folder."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((TEMP_SUFFIX, LOCK_SUFFIX)))


def is_fifo(path: Path) -> bool:
    """Say whether a path is (still) a FIFO."""
    return stat.S_ISFIFO(os.lstat(path).st_mode)


def is_char_device(path: Path) -> bool:
    """Say whether a path is (still) a character device."""
    return stat.S_ISCHR(os.stat(path).st_mode)


def mcap_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """Read a log with mcap's own reader; return (topic, log time, data) for every message."""
    with path.open("rb") as f:
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in make_reader(f).iter_messages()]


def wait_until(condition: Callable[[], bool], what: str, proc: subprocess.Popen[str]) -> None:
    """Poll `condition` until it holds; fail, naming `what`, when the run ends first or at the deadline."""
    deadline = time.monotonic() + RUN_S
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"pedlog run ended (exit {proc.returncode}) while waiting for {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"waited {RUN_S:.0f} s for {what}")
        time.sleep(0.01)


# -- the rule itself (pedlog.paths) ------------------------------------------------------------------------------


def test_an_input_is_never_an_output_through_any_link(tmp_path: Path, log: Path) -> None:
    hard, soft, folder = tmp_path / "hard.mcap", tmp_path / "soft.mcap", tmp_path / "via"
    hard.hardlink_to(log)
    soft.symlink_to(log)
    folder.symlink_to(tmp_path, target_is_directory=True)
    for what in ("output log", "rerun recording", "summary JSON", "export"):
        for out in (log, hard, soft, folder / "in.mcap", tmp_path / "." / "in.mcap"):
            with pytest.raises(OutputError, match=f"is the input log itself; give a different path for the {what}"):
                check_outputs({what: out}, [log], force=True)
        # The input as the one given through a link, the output as the file itself: the same file still.
        with pytest.raises(OutputError, match="is the input log itself"):
            check_outputs({what: log}, [soft], force=True)


def test_two_outputs_of_one_run_never_share_a_file(tmp_path: Path, log: Path) -> None:
    out, rrd = tmp_path / "out.mcap", tmp_path / "out.rrd"
    with pytest.raises(OutputError, match=r"out\.mcap: is also the output log; give the summary JSON a path of its own"):
        check_outputs({"output log": out, "rerun recording": rrd, "summary JSON": out}, [log], force=True)
    out.write_bytes(b"an earlier output")
    (tmp_path / "alias.json").hardlink_to(out)
    with pytest.raises(OutputError, match=r"alias\.json: is also the output log"):
        check_outputs({"output log": out, "summary JSON": tmp_path / "alias.json"}, [log], force=True)
    # One output under one of the other's temporary names or its lock file: removed as stale, or after the run.
    for aux in (new_temp_path(out), lock_path_for(out)):
        with pytest.raises(OutputError, match="is also the output log"):
            check_outputs({"output log": out, "rerun recording": aux}, [log], force=True)
        with pytest.raises(OutputError, match="is also the rerun recording"):
            check_outputs({"rerun recording": aux, "output log": out}, [log], force=True)
    check_outputs({"output log": out, "rerun recording": rrd, "summary JSON": None}, [log], force=True)


def test_an_input_under_an_outputs_temporary_or_lock_name_is_refused(tmp_path: Path, log: Path) -> None:
    # A stale temporary file is removed when the name is locked, and the lock file after the run: an input there would go.
    out = tmp_path / "in.json"
    for aux in (new_temp_path(out), lock_path_for(out)):
        aux.hardlink_to(log)
        with pytest.raises(OutputError, match=rf"{aux.name}: is a temporary or lock file name of the summary JSON in\.json"):
            check_outputs({"summary JSON": out}, [aux], force=True)
        check_outputs({"summary JSON": out}, [log], force=True)  # the same file under its own name is not in the way


@pytest.mark.parametrize("what", ["output log", "rerun recording", "summary JSON", "export"])
def test_a_fifo_or_device_is_never_an_output_even_forced(tmp_path: Path, what: str) -> None:
    fifo, link = tmp_path / "pipe", tmp_path / "null-link"
    os.mkfifo(fifo)
    link.symlink_to("/dev/null")
    fifo_msg = rf"pipe: is a FIFO \(named pipe\), not a regular file; give a file path for the {what}"
    with pytest.raises(OutputError, match=fifo_msg):
        check_outputs({what: fifo}, [], force=True)
    for target in (Path("/dev/null"), link):
        with pytest.raises(OutputError, match=f"is a character device, not a regular file; give a file path for the {what}"):
            check_outputs({what: target}, [], force=True)
    assert is_fifo(fifo) and link.is_symlink() and is_char_device(Path("/dev/null"))


def test_missing_folder_and_unforced_overwrite_are_refused(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "s.json"
    with pytest.raises(OutputError, match=f"folder {tmp_path / 'no'} does not exist; create it or choose another path"):
        check_outputs({"summary JSON": missing}, [], force=True)
    existing = tmp_path / "s.json"
    existing.write_text("keep me")
    with pytest.raises(OutputError, match=r"s\.json: summary JSON exists; pass --force to overwrite it"):
        check_outputs({"summary JSON": existing}, [], force=False)
    check_outputs({"summary JSON": existing}, [], force=True)
    assert existing.read_text() == "keep me"


def test_a_fifo_or_device_input_is_refused_before_it_is_opened(tmp_path: Path, log: Path) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match=r"pipe\.mcap: is a FIFO \(named pipe\), not a regular file; give pedlog the \.mcap"):
        check_input_path(fifo)  # returning at all shows it was not opened: nobody writes into the FIFO
    with pytest.raises(InputError, match="/dev/null: is a character device, not a regular file"):
        check_input_path("/dev/null")
    check_input_path(log)
    check_input_path(tmp_path)  # a folder is the reader's to refuse, with its own message
    check_input_path(tmp_path / "missing.mcap")


# -- a lock on each output name, a temporary name per run (case 2) ------------------------------------------------


def _hold_in_child(out: Path) -> subprocess.Popen[str]:
    """Start a process that holds the lock on `out`'s name (as a run does) until its stdin closes; wait until it does."""
    code = ("import sys\nfrom pedlog.paths import hold_outputs\n"
            "with hold_outputs({'output log': sys.argv[1]}):\n    print('held', flush=True)\n    sys.stdin.read()\n")
    child = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdout.readline() == "held\n"  # a condition: it holds the lock now
    return child


def test_a_held_name_refuses_every_writer_and_changes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    holder = _hold_in_child(out)  # another process: within one, the locks are reentrant
    try:
        before = sorted(os.listdir(tmp_path))
        assert before == [lock_path_for(out).name]
        busy = rf"^another pedlog run is writing {out}; wait for it to finish or choose another path for the summary JSON$"
        with pytest.raises(OutputError, match=busy):
            TempFile(out, "summary JSON").take()
        with pytest.raises(OutputError, match=busy), hold_outputs({"summary JSON": out}):
            pass
        with pytest.raises(OutputError, match=busy):
            write_atomic(out, "{}", what="summary JSON")
        assert sorted(os.listdir(tmp_path)) == before  # no temporary file, no second lock file, no output
    finally:
        holder.communicate("")
    assert holder.returncode == 0 and os.listdir(tmp_path) == []  # the lock file went with the lock
    write_atomic(out, '{"again": 2}', what="summary JSON")
    assert json.loads(out.read_text()) == {"again": 2} and temps(tmp_path) == []


def test_a_killed_writers_leftovers_go_and_a_live_ones_stay(tmp_path: Path) -> None:
    """What an interrupted Ray batch does for its tasks (pedlog.batch.engines): only files whose locks are free go."""
    out = tmp_path / "a.annotated.mcap"
    code = ("import sys\nfrom pedlog.paths import TempFile, hold_outputs\n"
            "with hold_outputs({'output log': sys.argv[1]}):\n"
            "    import os; t = TempFile(sys.argv[1], 'output log'); os.write(t.take(), b'half')\n"
            "    print('writing', flush=True)\n    sys.stdin.read()\n")
    child = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline() == "writing\n"
        left = sorted(os.listdir(tmp_path))
        assert [n.endswith(LOCK_SUFFIX) for n in left] == [False, True]  # the temporary output, the lock file
        assert remove_leftovers(out, wait_s=0.2) == [] and sorted(os.listdir(tmp_path)) == left  # alive: they stay
        child.kill()  # SIGKILL: no clean-up of its own
        child.wait()
        removed = remove_leftovers(out, wait_s=5.0)
        assert sorted(p.name for p in removed) == left and os.listdir(tmp_path) == []
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_each_writer_has_a_temporary_name_of_its_own_and_the_lock_is_reentrant(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    with hold_outputs({"summary JSON": out}) as locks:
        first, second = TempFile(out, "summary JSON"), TempFile(out, "summary JSON")
        os.write(first.take(), b'{"first": 1}')
        os.write(second.take(), b'{"second": 2}')
        assert first.temp != second.temp and temp_paths_for(out) == sorted([first.temp, second.temp])
        second.discard()
        first.commit()
        assert json.loads(out.read_text()) == {"first": 1} and locks.removed == []
        assert lock_path_for(out).exists()  # still held by the run, until its end
    assert sorted(os.listdir(tmp_path)) == ["s.json"]


def test_only_temporary_files_whose_locks_are_free_are_removed(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    killed = [new_temp_path(out), tmp_path / ".s.json.1-0badcafe.pedlog-tmp"]
    for k in killed:
        k.write_bytes(b"left by a run that was killed")
    # A writer that is alive without the name's lock (a rerun child whose parent was killed) holds its own file's lock.
    alive = TempFile(out, "summary JSON", lock_name=False)
    os.write(alive.take(), b"still being written")
    others = [tmp_path / ".s.json.other.pedlog-tmp", tmp_path / ".t.json.1-0badcafe.pedlog-tmp"]  # not s.json's
    for o in others:
        o.write_bytes(b"not a temporary file of s.json")
    (tmp_path / ".s.json.2-0badcafe.pedlog-tmp").symlink_to(others[0])  # a link pedlog never made: left alone
    tf = TempFile(out, "summary JSON")
    fd = tf.take()
    assert tf.stale in killed and os.fstat(fd).st_size == 0
    with hold_outputs({"summary JSON": out}) as locks:  # the same process: the same lock, the same removals
        assert sorted(locks.removed) == sorted(killed)
    assert not any(k.exists() for k in killed) and alive.temp.read_bytes() == b"still being written"
    assert all(o.read_bytes() == b"not a temporary file of s.json" for o in others)
    assert (tmp_path / ".s.json.2-0badcafe.pedlog-tmp").is_symlink()
    tf.discard()
    alive.discard()
    assert temps(tmp_path) == sorted([*(o.name for o in others), ".s.json.2-0badcafe.pedlog-tmp"])


def test_a_lock_file_left_by_a_killed_run_is_taken_and_removed(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    lock_path_for(out).write_bytes(b"")  # its lock died with its process
    with hold_outputs({"output log": out}):
        pass
    assert os.listdir(tmp_path) == []


_HAMMER = """
import os, sys
from pedlog.errors import OutputError
from pedlog.paths import hold_outputs
out, marker, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
done = 0
while done < rounds:
    try:
        with hold_outputs({"output log": out}):
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # FileExistsError: two holders at once
            os.close(fd)
            os.unlink(marker)
    except OutputError as err:
        assert "another pedlog run is writing" in str(err), err
        continue
    done += 1
print("ok")
"""


def test_the_lock_excludes_across_processes_while_lock_files_come_and_go(tmp_path: Path) -> None:
    # Each holding creates the lock file and removes it on release: a process that opened the old file just before
    # must find it gone and retry, never hold a lock on a removed file beside one on the new file.
    out, marker = tmp_path / "out.mcap", tmp_path / "marker"
    procs = [subprocess.Popen([sys.executable, "-c", _HAMMER, str(out), str(marker), "300"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [p.communicate(timeout=RUN_S) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err for _, err in results]
    assert os.listdir(tmp_path) == []


def _writers_elsewhere(kind: str, *paths: Path) -> list[str]:
    """Open a writer of `kind` on each path in another process (within one, the name locks are reentrant); return
    what each said: its OutputError, or "opened"."""
    code = (
        "import sys\nfrom pedlog.errors import OutputError\n"
        "from pedlog.io.sink import OutputLog\n"
        "for p in sys.argv[2:]:\n"
        "    try:\n"
        "        if sys.argv[1] == 'log':\n"
        "            OutputLog(p, force=True).open().abort()\n"
        "        else:\n"
        "            from pedlog.review.viz import RerunSink\n"
        "            RerunSink(save=p).abort()\n"
        "        print('opened')\n"
        "    except OutputError as err:\n"
        "        print(err)\n"
    )
    r = subprocess.run([sys.executable, "-c", code, kind, *map(str, paths)], capture_output=True, text=True,
                       timeout=REFUSE_S, check=False)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def test_a_second_output_log_on_one_name_refuses_and_the_first_stays_valid(tmp_path: Path, log: Path) -> None:
    out = tmp_path / "out.mcap"
    with OutputLog(out) as first:
        cid = first.add_channel("/x", "json", "x", "jsonschema", b"{}")
        first.write(cid, 1, 1, b'{"n": 1}')
        held = os.stat(first.temp_path)
        busy = "another pedlog run is writing {}; wait for it to finish or choose another path for the output log"
        spelled = tmp_path / "." / "out.mcap"  # the same name spelled otherwise
        assert _writers_elsewhere("log", out, spelled) == [busy.format(out), busy.format(spelled)]
        again = os.stat(first.temp_path)
        assert (again.st_ino, again.st_size) == (held.st_ino, held.st_size)  # nobody removed or emptied it
        assert temp_paths_for(out) == [first.temp_path]
        first.write(cid, 2, 2, b'{"n": 2}')
    assert mcap_messages(out) == [("/x", 1, b'{"n": 1}'), ("/x", 2, b'{"n": 2}')] and temps(tmp_path) == []


def test_a_second_rerun_recording_on_one_name_refuses(tmp_path: Path) -> None:
    from pedlog.review.viz import RerunSink

    rrd = tmp_path / "out.rrd"
    first = RerunSink(save=rrd)
    busy = f"another pedlog run is writing {rrd}; wait for it to finish or choose another path for the rerun recording"
    assert _writers_elsewhere("rrd", rrd) == [busy]
    assert len(temp_paths_for(rrd)) == 1 and not rrd.exists()
    first.close()
    assert rrd.read_bytes()[:4] == b"RRF2" and temps(tmp_path) == []


def test_an_export_onto_a_name_being_written_refuses(tmp_path: Path, log: Path) -> None:
    out = tmp_path / "t.csv"
    holder = _hold_in_child(out)
    try:
        with pytest.raises(OutputError, match=rf"^another pedlog run is writing {out}; .* for the export$"):
            export_log(log, "csv", out, force=True)
        assert temps(tmp_path) == [lock_path_for(out).name] and not out.exists()
    finally:
        holder.communicate("")
    assert temps(tmp_path) == []


# -- pedlog run: --summary-json, FIFOs, devices, links (case 1 and 10) ------------------------------------------------


def test_summary_json_is_never_the_input(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    digest = sha(log)
    out = tmp_path / "out.mcap"
    hard, soft = tmp_path / "hard.json", tmp_path / "soft.json"
    hard.hardlink_to(log)
    soft.symlink_to(log)
    for target in (log, hard, soft):
        for force in ([], ["--force"]):
            rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--summary-json", str(target), *force], capsys)
            assert rc == 1
            assert err == (f"pedlog: error: {target}: is the input log itself; give a different path for the summary "
                           "JSON (pedlog never modifies its input)\n")
    assert sha(log) == digest and not out.exists() and temps(tmp_path) == []


def test_summary_json_is_never_the_output_log(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out.mcap"
    rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--summary-json", str(out)], capsys)
    assert rc == 1 and err == f"pedlog: error: {out}: is also the output log; give the summary JSON a path of its own\n"
    assert not out.exists()
    out.write_bytes(b"a finished output of an earlier run")
    rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--force", "--summary-json", str(out)], capsys)
    assert rc == 1 and "is also the output log" in err
    assert out.read_bytes() == b"a finished output of an earlier run" and temps(tmp_path) == []


def test_summary_json_into_a_missing_folder_is_refused_before_any_work(
    tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, summary = tmp_path / "out.mcap", tmp_path / "no" / "s.json"
    rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--summary-json", str(summary)], capsys)
    assert rc == 1
    assert err == (f"pedlog: error: {summary}: folder {summary.parent} does not exist; create it or choose another "
                   "path for the summary JSON\n")
    assert not out.exists() and temps(tmp_path) == []  # refused before the output was written, not after


def test_an_existing_summary_json_needs_force(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    summary.write_text("keep me")
    rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--summary-json", str(summary)], capsys)
    assert rc == 1 and err == f"pedlog: error: {summary}: summary JSON exists; pass --force to overwrite it\n"
    assert summary.read_text() == "keep me" and not out.exists()
    rc, err = pedlog(["run", str(log), "-o", str(out), "--quiet", "--force", "--summary-json", str(summary)], capsys)
    assert rc == 0 and err == ""
    written = json.loads(summary.read_text())
    assert written["output"] == str(out) and sum(written["frames"].values()) == 3
    assert out.exists() and temps(tmp_path) == []


@pytest.mark.parametrize("option", ["-o", "--rerun-save", "--summary-json"])
def test_a_fifo_is_never_replaced_by_an_output(
    tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str], option: str
) -> None:
    fifo, out = tmp_path / "pipe", tmp_path / "out.mcap"
    os.mkfifo(fifo)
    # A reader is there: a run that wrongly wrote into the FIFO would not block on it, and what it wrote shows.
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    what = {"-o": "output log", "--rerun-save": "rerun recording", "--summary-json": "summary JSON"}[option]
    args = ["run", str(log), "--quiet", "--force", option, str(fifo)]
    try:
        rc, err = pedlog([*args, "-o", str(out)] if option != "-o" else args, capsys)
        assert os.read(reader, 1 << 16) == b""  # nothing was written into it
    finally:
        os.close(reader)
    assert rc == 1
    assert err == (f"pedlog: error: {fifo}: is a FIFO (named pipe), not a regular file; give a file path for the {what} "
                   "(pedlog never replaces one)\n")
    assert is_fifo(fifo) and not out.exists() and temps(tmp_path) == []


def test_a_device_is_never_replaced_by_the_output_log(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The device is reached through a symlink of the test's own: were the rule broken, the run would replace the link,
    # never /dev/null itself (these tests may run as root).
    link = tmp_path / "null.mcap"
    link.symlink_to("/dev/null")
    rc, err = pedlog(["run", str(log), "-o", str(link), "--quiet", "--force"], capsys)
    assert rc == 1
    assert err == (f"pedlog: error: {link}: is a character device, not a regular file; give a file path for the output "
                   "log (pedlog never replaces one)\n")
    assert link.is_symlink() and os.readlink(link) == "/dev/null" and is_char_device(Path("/dev/null"))
    assert temps(tmp_path) == []


@pytest.mark.parametrize("option", ["-o", "--rerun-save"])
@pytest.mark.parametrize("link", ["hard", "soft"])
def test_a_link_to_the_input_is_never_an_output(
    tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str], option: str, link: str
) -> None:
    digest = sha(log)
    alias = tmp_path / "alias"
    if link == "hard":
        alias.hardlink_to(log)
    else:
        alias.symlink_to(log)
    out = tmp_path / "out.mcap"
    args = ["run", str(log), "--quiet", "--force", option, str(alias)]
    rc, err = pedlog([*args, "-o", str(out)] if option != "-o" else args, capsys)
    what = {"-o": "output log", "--rerun-save": "rerun recording"}[option]
    assert rc == 1
    assert err == (f"pedlog: error: {alias}: is the input log itself; give a different path for the {what} "
                   "(pedlog never modifies its input)\n")
    assert sha(log) == digest and alias.exists() and not out.exists() and temps(tmp_path) == []


def test_a_fifo_as_input_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo, out = tmp_path / "pipe.mcap", tmp_path / "out.mcap"
    os.mkfifo(fifo)
    # A child process, so that a regression (open() waiting for a writer forever) fails at the deadline, not hangs.
    try:
        r = subprocess.run([sys.executable, "-m", "pedlog", "run", str(fifo), "-o", str(out)],
                           capture_output=True, text=True, timeout=REFUSE_S, check=False)
    except subprocess.TimeoutExpired:
        pytest.fail(f"pedlog run on a FIFO was still waiting after {REFUSE_S:.0f} s (it opened the FIFO)")
    assert r.returncode == 1
    assert r.stderr == (f"pedlog: error: {fifo}: is a FIFO (named pipe), not a regular file; give pedlog the .mcap "
                        "file itself (it reads a log more than once)\n")
    assert is_fifo(fifo) and not out.exists() and temps(tmp_path) == []


# -- two runs on one output at once (case 2) ----------------------------------------------------------------------


def _first_run_stopped_mid_way(cmd: list[str], out: Path) -> tuple[subprocess.Popen[str], Path]:
    """Start a run, wait until it writes its temporary file, and stop it (SIGSTOP) there; return it and that file."""
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: bool(temp_paths_for(out)), "the first run's temporary file", first)
    # Stopped, the first run holds its locks for as long as the second one takes: no race on timing.
    first.send_signal(signal.SIGSTOP)
    (tmp,) = temp_paths_for(out)
    assert first.poll() is None and tmp.exists(), "the first run ended before it could be stopped mid-way"
    return first, tmp


def _second_run_refuses(cmd: list[str], out: Path, tmp: Path) -> None:
    """Run the same command twice more (also with --force): each refuses in one line and changes nothing."""
    folder = out.parent
    held = os.stat(tmp)
    before = sorted(os.listdir(folder))
    assert before == sorted([tmp.name, lock_path_for(out).name])
    for force in ([], ["--force"]):
        second = subprocess.run([*cmd, *force], capture_output=True, text=True, timeout=REFUSE_S, check=False)
        assert second.returncode == 1
        assert second.stderr == (f"pedlog: error: another pedlog run is writing {out}; wait for it to finish or "
                                 "choose another path for the output log\n")
        now = os.stat(tmp)
        assert (now.st_ino, now.st_size) == (held.st_ino, held.st_size) and sorted(os.listdir(folder)) == before


def test_a_second_run_on_the_same_output_refuses_and_the_first_finishes_valid(tmp_path: Path, long_log: Path) -> None:
    out = tmp_path / "out.mcap"
    cmd = [sys.executable, "-m", "pedlog", "run", str(long_log), "-o", str(out), "--quiet"]
    first, tmp = _first_run_stopped_mid_way(cmd, out)
    try:
        _second_run_refuses(cmd, out, tmp)
        first.send_signal(signal.SIGCONT)
        _, err = first.communicate(timeout=RUN_S)
    finally:
        if first.poll() is None:
            first.send_signal(signal.SIGCONT)
            first.kill()
            first.wait()
    assert first.returncode == 0, err
    assert "removed" not in err  # the first run's file was never taken for a killed run's
    written = mcap_messages(out)
    inputs = mcap_messages(long_log)
    assert [m for m in written if m[0] == "/camera/image_raw/compressed"] == [
        m for m in inputs if m[0] == "/camera/image_raw/compressed"
    ] and len(inputs) > LONG_FRAMES
    assert sum(1 for m in written if m[0].endswith("/pedlog/pedestrians")) == LONG_FRAMES
    assert sorted(os.listdir(tmp_path)) == ["out.mcap"]  # no temporary file, no lock file


def test_after_the_first_run_is_killed_a_new_run_removes_its_file_and_succeeds(tmp_path: Path, long_log: Path) -> None:
    out = tmp_path / "out.mcap"
    cmd = [sys.executable, "-m", "pedlog", "run", str(long_log), "-o", str(out), "--quiet"]
    first, tmp = _first_run_stopped_mid_way(cmd, out)
    try:
        _second_run_refuses(cmd, out, tmp)
    finally:
        first.kill()  # SIGKILL: no clean-up at all; its locks die with it, its files stay
        first.wait()
    assert sorted(os.listdir(tmp_path)) == sorted([tmp.name, lock_path_for(out).name])
    third = subprocess.run([*cmd, "--max-frames", "5"], capture_output=True, text=True, timeout=RUN_S, check=False)
    assert third.returncode == 0, third.stderr
    assert third.stderr == f"pedlog: warning: removed {tmp}, left by an earlier run that was killed\n"
    assert sum(1 for m in mcap_messages(out) if m[0].endswith("/pedlog/pedestrians")) == 5
    assert sorted(os.listdir(tmp_path)) == ["out.mcap"]
