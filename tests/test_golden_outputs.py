"""The outputs of four logs, held to fingerprints taken before the layout change (tests/golden.py says what is held).

If a change is meant to alter the output (a new model, a new field), regenerate tests/data/golden_outputs.json with
`python tests/golden.py --write` and say so in the commit.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from golden import CASE_OPTIONS, GOLDEN, build_cases, fingerprint, input_sha
from pedlog.pipeline import RunConfig, run
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_foxglove_json, write_foxglove_protobuf, write_ros1
from pedlog.types import CameraModel, Transform

WRITERS = {"ros1": write_ros1, "foxglove_protobuf": write_foxglove_protobuf, "foxglove_json": write_foxglove_json}


@pytest.fixture(scope="module")
def cases(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_cases(tmp_path_factory.mktemp("golden"), Path(SAMPLE_LOG), WRITERS, CameraModel, Transform)


@pytest.mark.parametrize("name", sorted(CASE_OPTIONS))
def test_output_matches_its_fingerprint(name: str, cases: dict[str, Path], tmp_path: Path) -> None:
    expected = json.loads(GOLDEN.read_text())[name]
    log = cases[name]
    assert input_sha(log) == expected["input"], "the golden input itself changed (writers or sample): regenerate"
    out = tmp_path / "out.mcap"
    run(RunConfig(input=log, output=out, command_line="golden", **CASE_OPTIONS[name]))
    got = fingerprint(out)
    want = expected["output"]
    assert got["channels"] == want["channels"]
    assert got["attachments"] == want["attachments"]
    assert got["metadata"] == want["metadata"]
    assert got["pedestrians"].keys() == want["pedestrians"].keys()
    for topic, messages in want["pedestrians"].items():
        assert len(got["pedestrians"][topic]) == len(messages)
        for k, (a, b) in enumerate(zip(got["pedestrians"][topic], messages, strict=True)):
            assert a == b, f"{name} {topic} message {k} differs"
    assert input_sha(log) == expected["input"], "the run changed its input"
