"""`pedlog batch`: input discovery, output naming, local (spawned processes) and Ray engines, skip / force, exit status."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from pedlog import batch
from pedlog.cli import batch as cli_batch
from pedlog.cli.options import Parser
from pedlog.errors import InputError, OutputError, UsageError
from pedlog.pipeline import RunConfig
from pedlog.testing.logwriters import write_ros2
from pedlog.types import CameraModel, Transform

H, W = 120, 160
N_FRAMES = 3
# Few, large search windows keep each log well under a second on a small machine.
MIN_HEIGHT = 90.0


def _camera() -> CameraModel:
    return CameraModel(W, H, 150.0, 150.0, 79.5, 59.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")


def _tf() -> Transform:
    return Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))


def _write_log(path: Path, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(N_FRAMES)]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_ros2(path, frames, _camera(), encoding="jpeg", tf_static=_tf())
    return path


@pytest.fixture
def logs(tmp_path: Path) -> Path:
    """A folder of three good logs (one in a subfolder) and a corrupt one: random bytes named .mcap."""
    d = tmp_path / "drives"
    _write_log(d / "drive_01.mcap", 1)
    _write_log(d / "drive_02.mcap", 2)
    _write_log(d / "day2" / "drive_03.mcap", 3)
    (d / "broken.mcap").write_bytes(np.random.default_rng(9).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return d


def _cfgs(logs: Path, out: Path, model: Path, **kw: object) -> list[RunConfig]:
    base = RunConfig(input=Path(), output=Path(), model=model, min_height_px=MIN_HEIGHT, **kw)
    out.mkdir(exist_ok=True)
    return batch.plan(batch.discover_logs([logs], exclude=out), out, base)


def _by_name(results: list[batch.LogResult]) -> dict[str, batch.LogResult]:
    return {r.name: r for r in results}


# -- discovery and naming -----------------------------------------------------------------------------------------------


def test_discover_folders_files_globs_in_stable_order(tmp_path: Path) -> None:
    for rel in (
        "b/x.mcap",
        "a/y.MCAP",
        "a/sub/z.mcap",
        "a/notes.txt",
        "a/.x.mcap",
        "a/._y.mcap",
        "out/x.annotated.mcap",
    ):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    got = batch.discover_logs([tmp_path / "a", str(tmp_path / "b" / "*.mcap"), tmp_path / "a" / "y.MCAP"])
    assert got == [tmp_path / "a/sub/z.mcap", tmp_path / "a/y.MCAP", tmp_path / "b/x.mcap"]
    # The output folder inside an input folder is never searched: a re-run must not take outputs for inputs.
    got = batch.discover_logs([tmp_path], exclude=tmp_path / "out")
    assert tmp_path / "out/x.annotated.mcap" not in got and len(got) == 3


def test_discover_reports_missing_paths_and_empty_inputs(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.mcap: no such file or folder"):
        batch.discover_logs([tmp_path / "nope.mcap"])
    with pytest.raises(InputError, match=r"\*\.mcap: the pattern matches no file"):
        batch.discover_logs([str(tmp_path / "*.mcap")])
    with pytest.raises(InputError, match=r"no \.mcap logs found in"):
        batch.discover_logs([tmp_path])


def test_output_names_hash_colliding_stems_only(tmp_path: Path) -> None:
    a, b, c = tmp_path / "d1/run.mcap", tmp_path / "d2/RUN.mcap", tmp_path / "d3/other.mcap"
    names = batch.output_names([a, b, c])
    assert names[c] == "other"
    assert names[a].startswith("run-") and names[b].startswith("RUN-") and names[a][4:] != names[b][4:]
    assert len(names[a]) == len("run-") + 8
    # Deterministic: the same name whatever the order of the inputs.
    assert batch.output_names([c, b, a]) == names


def test_exit_status_and_table() -> None:
    done = batch.LogResult("/x/a.mcap", "/o/a.annotated.mcap", batch.Status.DONE, 6, 2, 1.23)
    bad = batch.LogResult("/x/b.mcap", "", batch.Status.FAILED, reason="/x/b.mcap: not an MCAP file")
    dmg = batch.LogResult("/x/c.mcap", "", batch.Status.DAMAGED, 3, 0, 0.5, reason="truncated")
    skip = batch.LogResult("/x/d.mcap", "", batch.Status.SKIPPED, reason="output exists")
    assert batch.exit_status([done, skip]) == 0
    assert batch.exit_status([done, dmg]) == 3
    assert batch.exit_status([dmg, bad, done]) == 1
    table = batch.format_table([done, bad, dmg, skip])
    lines = table.splitlines()
    assert lines[0].split() == ["log", "status", "frames", "detections", "seconds", "reason"]
    assert lines[1].split() == ["a.mcap", "done", "6", "2", "1.2"]
    assert lines[2].split()[:5] == ["b.mcap", "failed", "-", "-", "0.0"] and lines[2].endswith("not an MCAP file")
    assert lines[-1] == "1 done, 1 skipped, 1 failed, 1 damaged of 4 logs"


def test_statuses_and_engines_keep_their_values() -> None:
    """The statuses are strings in the table, the progress lines and the summary JSON; the CLI's engines are batch's."""
    assert [str(s) for s in batch.Status] == ["done", "skipped", "failed", "damaged"]
    res = batch.LogResult("/x/a.mcap", "/o/a.annotated.mcap", batch.Status.DONE)
    assert json.loads(json.dumps(asdict(res)))["status"] == "done" and f"{res.status}" == "done"
    assert batch.ENGINES == cli_batch.ENGINES == tuple(batch.Engine) == ("local", "ray")


def test_ray_engine_without_ray_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_ray(name: str, *a: object, **kw: object) -> object:
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    cfg = RunConfig(input=Path("/nonexistent/a.mcap"), output=Path("/nonexistent/a.annotated.mcap"))
    with pytest.raises(UsageError, match=r"pip install 'pedlog\[ray\]'"):
        batch.run_batch([cfg], engine="ray")


# -- local engine ---------------------------------------------------------------------------------------------------------


def test_local_engine_two_jobs_failure_isolated_rerun_skips_force_redoes(
    logs: Path, tmp_path: Path, shipped_model: Path
) -> None:
    out = tmp_path / "out"
    lines: list[str] = []
    cfgs = _cfgs(logs, out, shipped_model)
    results = batch.run_batch(cfgs, engine="local", jobs=2, progress=lines.append)
    by = _by_name(results)
    assert [r.name for r in results] == ["broken.mcap", "drive_03.mcap", "drive_01.mcap", "drive_02.mcap"]
    assert by["broken.mcap"].status == "failed"
    assert "broken.mcap: not an MCAP file" in by["broken.mcap"].reason and "\n" not in by["broken.mcap"].reason
    for name in ("drive_01", "drive_02", "drive_03"):
        r = by[f"{name}.mcap"]
        assert r.status == "done" and r.frames == N_FRAMES and r.seconds > 0, r.reason
        assert r.output == str(out / f"{name}.annotated.mcap")
        assert batch.output_complete(out / f"{name}.annotated.mcap")
    assert not (out / "broken.annotated.mcap").exists()
    assert batch.exit_status(results) == 1
    assert len(lines) == 4 and all(line.startswith(f"[{k}/4] ") for k, line in enumerate(lines, 1))
    assert any(line.endswith(f"drive_01.mcap done {N_FRAMES} frames " + line.split()[-2] + " s") for line in lines)

    # Re-run: finished outputs are skipped, the failed log is tried again, an unfinished output (here: truncated,
    # as a copy cut short leaves it) is redone even without --force. A hard link made now tells a skipped output (still
    # the same file, same bytes) from a rewritten one (written under a temporary name and renamed: another file),
    # whatever the clock's resolution; the link also keeps the old inode from being reused.
    done = out / "drive_01.annotated.mcap"
    kept = tmp_path / "drive_01.before.mcap"
    kept.hardlink_to(done)
    before = done.read_bytes()
    cut = out / "drive_02.annotated.mcap"
    cut.write_bytes(cut.read_bytes()[:-100])
    assert not batch.output_complete(cut)
    again = _by_name(batch.run_batch(_cfgs(logs, out, shipped_model), engine="local", jobs=2))
    assert {n: r.status for n, r in again.items()} == {
        "broken.mcap": "failed",
        "drive_01.mcap": "skipped",
        "drive_02.mcap": "done",
        "drive_03.mcap": "skipped",
    }
    assert batch.output_complete(cut)
    assert done.samefile(kept) and done.read_bytes() == before  # skipped: not opened for writing, not replaced

    # --force redoes every log.
    forced = _by_name(batch.run_batch(_cfgs(logs, out, shipped_model, force=True), engine="local", jobs=2))
    assert [forced[f"drive_0{k}.mcap"].status for k in (1, 2, 3)] == ["done"] * 3, [r.reason for r in forced.values()]
    assert not done.samefile(kept) and batch.output_complete(done)  # redone: a new file took the name
    assert kept.read_bytes() == before  # the old file was left as it was, not written into before the rename


class _KillsWorker:
    """Unpickled in a worker process, ends it on the spot, as a segfault or an out-of-memory kill would."""

    def __reduce__(self) -> tuple[object, tuple[int]]:
        import os

        return os._exit, (70,)


def test_local_engine_pins_a_dying_worker_on_its_log(tmp_path: Path, shipped_model: Path) -> None:
    good = _write_log(tmp_path / "good.mcap", 1)
    out = tmp_path / "out"
    out.mkdir()
    cfgs = batch.plan(
        [good, good.with_name("dies.mcap")], out, RunConfig(Path(), Path(), model=shipped_model, min_height_px=MIN_HEIGHT)
    )
    cfgs[1] = replace(cfgs[1], camera_file=_KillsWorker())
    by = _by_name(batch.run_batch(cfgs, engine="local", jobs=2))
    assert by["good.mcap"].status == "done", by["good.mcap"].reason
    assert by["dies.mcap"].status == "failed"
    assert by["dies.mcap"].reason.endswith(
        "its worker process died (crashed, or killed for lack of memory); the log was "
        "not processed (run it alone with `pedlog run` to see why)"
    )


# -- ray engine -----------------------------------------------------------------------------------------------------------


def test_ray_engine_runs_each_log_as_a_task_and_skips_on_rerun(
    local_ray, logs: Path, tmp_path: Path, shipped_model: Path
) -> None:
    out = tmp_path / "out"
    lines: list[str] = []
    cfgs = _cfgs(logs, out, shipped_model)
    cfgs.append(replace(cfgs[0], input=tmp_path / "dies.mcap", camera_file=_KillsWorker()))
    results = batch.run_batch(cfgs, engine="ray", progress=lines.append)
    by = _by_name(results)
    assert by["dies.mcap"].status == "failed" and "its Ray task failed" in by["dies.mcap"].reason
    assert by["broken.mcap"].status == "failed" and "not an MCAP file" in by["broken.mcap"].reason
    assert all(by[f"drive_0{k}.mcap"].status == "done" and by[f"drive_0{k}.mcap"].frames == N_FRAMES for k in (1, 2, 3)), [
        r.reason for r in by.values()
    ]
    assert all(batch.output_complete(out / f"drive_0{k}.annotated.mcap") for k in (1, 2, 3))
    assert sorted(line.split()[0] for line in lines) == [f"[{k}/5]" for k in range(1, 6)]
    # The batch joined the running instance and left it running for its owner.
    assert local_ray.is_initialized()
    again = _by_name(batch.run_batch(_cfgs(logs, out, shipped_model), engine="ray", jobs=1))
    assert [again[f"drive_0{k}.mcap"].status for k in (1, 2, 3)] == ["skipped"] * 3


# -- command line -----------------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="pedlog")
    cli_batch.add_parser(p.add_subparsers(dest="command", parser_class=Parser))
    return p


def test_batch_command_table_summary_json_and_exit_status(
    logs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], shipped_model: Path
) -> None:
    out, rrd = tmp_path / "new" / "out", tmp_path / "rrd"
    argv = [
        "batch",
        str(logs / "drive_01.mcap"),
        str(logs / "broken.mcap"),
        "-o",
        str(out),
        "--jobs",
        "2",
        "--model",
        str(shipped_model),
        "--min-height",
        str(MIN_HEIGHT),
        "--rerun-save-dir",
        str(rrd),
        "--summary-json",
        str(tmp_path / "s.json"),
    ]
    code = cli_batch.handle(_parser().parse_args(argv))
    cap = capsys.readouterr()
    assert code == 1
    assert "drive_01.mcap done 3 frames" in cap.err and "broken.mcap failed: " in cap.err
    assert cap.out.splitlines()[-1] == "1 done, 1 failed of 2 logs"
    assert (out / "drive_01.annotated.mcap").is_file() and (rrd / "drive_01.rrd").is_file()
    saved = {Path(r["input"]).name: r for r in json.loads((tmp_path / "s.json").read_text())}
    assert saved["drive_01.mcap"]["status"] == "done" and saved["broken.mcap"]["status"] == "failed"
    code = cli_batch.handle(_parser().parse_args([*argv[:2], "-o", str(out), *argv[5:], "--quiet"]))
    assert code == 0 and capsys.readouterr().err == ""


def test_batch_command_rejects_single_log_viewer_options(tmp_path: Path) -> None:
    args = _parser().parse_args(["batch", str(tmp_path), "-o", str(tmp_path / "o"), "--rerun-save", "x.rrd"])
    with pytest.raises(UsageError, match=r"--rerun-save is for a single log \(pedlog run\); use --rerun-save-dir"):
        cli_batch.handle(args)
    (tmp_path / "f").write_text("")
    args = _parser().parse_args(["batch", str(tmp_path), "-o", str(tmp_path / "f")])
    with pytest.raises(OutputError, match="exists and is not a folder"):
        cli_batch.handle(args)
    with pytest.raises(UsageError, match="--jobs: expected a whole number of at least 1"):
        _parser().parse_args(["batch", str(tmp_path), "-o", str(tmp_path / "o"), "--jobs", "0"])
