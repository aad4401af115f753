"""A rosbag2 folder (metadata.yaml + its .mcap), written by rosbags as `ros2 bag record -s mcap` does, as an input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from logmakers import write_rosbag2_mcap
from pedlog.batch import discover_logs, output_names, plan, run_one
from pedlog.cli import main
from pedlog.errors import InputError
from pedlog.io.rosbag2 import bag_log
from pedlog.io.source import LogSource
from pedlog.pipeline import RunConfig
from pedlog.types import CameraModel, Transform

H, W = 48, 64
CAMERA = CameraModel(W, H, 60.0, 60.0, 31.5, 23.5, "plumb_bob", (0.0,) * 5, "cam_optical")
MOUNT = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), static=True)


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(2)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def _bag(folder: Path, **kw: object) -> Path:
    """Write a rosbag2 MCAP bag with rosbags; return its folder."""
    write_rosbag2_mcap(folder, _frames(), CAMERA, tf_static=MOUNT, frame_id="cam_optical", **kw)
    return folder


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


def test_run_reads_a_rosbag2_folder_as_its_one_mcap(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = _bag(tmp_path / "drive_07")
    out = tmp_path / "out.mcap"
    assert main(["run", str(bag), "-o", str(out), "--quiet"]) == 0
    got = _messages(out)
    inner = _messages(bag_log(bag))
    assert [m for m in got if "/pedlog/" not in m[0]] == inner  # the bag's messages, copied unchanged
    assert sum(t == "/camera/image_raw/pedlog/pedestrians" for t, _l, _d in got) == 4
    assert capsys.readouterr().err == ""


def test_info_reads_a_rosbag2_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = _bag(tmp_path / "drive_07")
    assert main(["info", str(bag), "--json"]) == 0
    assert "/camera/image_raw" in capsys.readouterr().out
    with LogSource(bag) as src:
        assert src.path == bag / "drive_07.mcap"
        assert [c.topic for c in src.cameras()] == ["/camera/image_raw"]


def test_batch_finds_a_bag_folder_as_one_log_named_for_it(tmp_path: Path) -> None:
    drives = tmp_path / "drives"
    bag = _bag(drives / "city.run")  # a dot in the folder's name: the output is named for the whole name
    loose = drives / "loose"
    loose.mkdir()
    shutil.copy(bag_log(bag), loose / "other.mcap")
    logs = discover_logs([drives])
    assert logs == [bag.resolve(), (loose / "other.mcap").resolve()]  # the bag's .mcap is not a log of its own
    assert discover_logs([bag]) == [bag.resolve()]
    assert output_names(logs) == {logs[0]: "city.run", logs[1]: "other"}
    (tmp_path / "out").mkdir()
    cfg = plan(logs[:1], tmp_path / "out", RunConfig(input=Path(), output=Path()))[0]
    result = run_one(cfg, threads=1)
    assert result.status.value == "done", result
    assert (tmp_path / "out" / "city.run.annotated.mcap").is_file()


def test_an_output_in_place_of_the_bags_mcap_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bag = _bag(tmp_path / "bag")
    before = bag_log(bag).read_bytes()
    assert main(["run", str(bag), "-o", str(bag_log(bag)), "--force", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "bag.mcap" in err and "input" in err and "Traceback" not in err
    assert bag_log(bag).read_bytes() == before


def _edit_metadata(bag: Path, **changes: object) -> Path:
    meta = bag / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    doc["rosbag2_bagfile_information"].update(changes)
    meta.write_text(yaml.safe_dump(doc))
    return meta


def test_a_split_bag_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Two files, as --max-bag-size splits a recording: the second written by rosbags too, then listed."""
    bag = _bag(tmp_path / "split")
    second = _bag(tmp_path / "part2", start_ns=1_700_000_001_000_000_000)
    shutil.move(bag_log(second), bag / "split_1.mcap")
    _edit_metadata(bag, relative_file_paths=["split.mcap", "split_1.mcap"])
    with pytest.raises(InputError, match=r"metadata\.yaml: the bag is split into 2 files \(split\.mcap, split_1\.mcap\);"
                                         r" pedlog reads one \.mcap per log: join it into one file first"):
        LogSource(bag)
    assert main(["run", str(bag), "-o", str(tmp_path / "o.mcap")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "split into 2 files" in err
    assert not (tmp_path / "o.mcap").exists()


def test_a_sqlite3_bag_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "db3"
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(bag, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(conn, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    assert main(["info", str(bag)]) == 1
    err = capsys.readouterr().err
    assert "storage_identifier is 'sqlite3', not 'mcap'; pedlog reads MCAP bags only" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"relative_file_paths": ["gone.mcap"]}, r"lists gone\.mcap, which is not in .*; the bag is incomplete"),
        ({"relative_file_paths": ["../elsewhere.mcap"]}, r"names '\.\./elsewhere\.mcap', which is not inside"),
        ({"relative_file_paths": []}, r"relative_file_paths lists no storage file"),
        ({"compression_mode": "FILE", "compression_format": "zstd"},
         r"the bag is compressed by rosbag2 \(compression_mode FILE, format zstd\)"),
    ],
)
def test_bad_metadata_is_one_line_naming_the_file(tmp_path: Path, change: dict, match: str) -> None:
    bag = _bag(tmp_path / "bag")
    (tmp_path / "elsewhere.mcap").write_bytes(bag_log(bag).read_bytes())
    _edit_metadata(bag, **change)
    with pytest.raises(InputError, match=r"bag/metadata\.yaml: (relative_file_paths )?" + match):
        LogSource(bag)


def test_a_folder_that_is_not_a_bag_and_a_broken_yaml(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"is a folder without a rosbag2 metadata\.yaml; give the \.mcap file itself"):
        LogSource(tmp_path)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(InputError, match=r"metadata\.yaml: not valid YAML \(line 2\); the bag's metadata is damaged"):
        LogSource(tmp_path)
    (tmp_path / "metadata.yaml").write_text(json.dumps({"something": 1}))
    with pytest.raises(InputError, match=r"has no rosbag2_bagfile_information mapping"):
        LogSource(tmp_path)
