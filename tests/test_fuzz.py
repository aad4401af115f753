"""Fuzz the input side with hypothesis: damaged logs, image payloads and calibrations raise only PedlogError.

The generators live in pedlog.testing.fuzz (shared with `python -m pedlog.testing.fuzz --seconds N` for longer runs).
Example counts are bounded so that the module stays under a minute on two busy cores; the number of cases run is
printed in the terminal summary and a minimum is asserted, so a run that silently generated nothing cannot pass.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pedlog.io.decode import RAW_ENCODINGS
from pedlog.testing import fuzz

COUNTS = {"logs": 0, "images": 0, "calibration": 0}
LOG_EXAMPLES = 100
IMAGE_EXAMPLES = 150
CALIBRATION_EXAMPLES = 150
_SETTINGS = {"deadline": None, "database": None, "suppress_health_check": list(HealthCheck), "print_blob": True}


class _Report:
    """A plugin registered at run time: pytest only calls hooks of conftest files and plugins, not test modules."""

    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter) -> None:
        """Print how many fuzz cases ran."""
        total = sum(COUNTS.values())
        per = ", ".join(f"{k}: {v}" for k, v in COUNTS.items())
        terminalreporter.write_line(f"pedlog fuzz: {total} hypothesis cases ran ({per})")


@pytest.fixture(scope="module", autouse=True)
def _report_counts(request: pytest.FixtureRequest) -> None:
    pm = request.config.pluginmanager
    if not pm.has_plugin("pedlog-fuzz-report"):
        pm.register(_Report(), "pedlog-fuzz-report")


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, bytes], dict[str, list]]:
    """The seed logs of every flavour, their length-field offsets and a scratch folder."""
    folder = tmp_path_factory.mktemp("fuzz")
    data = fuzz.build_seeds(folder)
    return folder, data, {k: fuzz.length_fields(v) for k, v in data.items()}


_ints = st.integers(min_value=0, max_value=2**20)
_huge = st.one_of(st.sampled_from(fuzz.HUGE_VALUES), st.integers(min_value=0, max_value=2**64 - 1))
log_ops = st.lists(
    st.one_of(
        st.tuples(st.just("flip"), _ints, st.integers(0, 254)),
        st.tuples(st.just("field"), _ints, _huge),
        st.tuples(st.just("word"), _ints, _huge),
        st.tuples(st.just("truncate"), _ints),
        st.tuples(st.just("splice"), _ints, st.integers(0, 4095), _ints),
        st.tuples(st.just("record"), st.sampled_from(("drop", "dup", "swap")), st.integers(0, 63), st.integers(0, 63)),
        st.tuples(st.just("graft"), st.integers(0, 15), st.integers(0, 63), st.integers(0, 63)),
    ),
    min_size=1,
    max_size=4,
)


def test_seed_logs_read_cleanly(seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Check the seeds themselves: every frame decodes and nothing is damaged, so mutations start from good logs."""
    folder, data, fields = seeds
    for name, raw in data.items():
        path = folder / f"clean-{name}.mcap"
        path.write_bytes(raw)
        counts = fuzz.consume_log(path)
        assert counts["frames"] == 3, (name, counts)
        assert counts["decode_errors"] == 0 and not counts["damaged"], (name, counts)
        assert counts["attachments"] == 1 and counts["metadata"] == 1, (name, counts)
        assert fields[name], name


def test_mutated_logs_raise_only_pedlog_errors(seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Flip bytes, corrupt length fields, truncate, splice and graft records: reading raises only PedlogError."""
    folder, data, fields = seeds
    names = sorted(data)

    @settings(max_examples=LOG_EXAMPLES, **_SETTINGS)
    @given(name=st.sampled_from(names), ops=log_ops)
    def case(name: str, ops: list[tuple]) -> None:
        COUNTS["logs"] += 1
        failure = fuzz.log_case(folder, data, fields, name, ops)
        assert failure is None, failure.report()

    before = COUNTS["logs"]
    case()
    assert COUNTS["logs"] - before >= LOG_EXAMPLES // 2


@pytest.mark.parametrize("name", sorted(fuzz.SEED_SPECS))
def test_truncated_at_every_record_boundary(name: str, seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Cut each seed at, just before and just after every record start: no exception but PedlogError."""
    folder, data, fields = seeds
    raw = data[name]
    starts = [start for _, start, _ in fuzz.records(raw)]
    starts = starts[:: max(1, len(starts) // 12)]  # a dozen records per seed keeps this under a few seconds
    cuts = sorted({c for start in starts for c in (start - 1, start + 1, start + 9)} | {len(raw) - 1, len(raw) - 8})
    for cut in cuts:
        COUNTS["logs"] += 1
        failure = fuzz.log_case(folder, data, fields, name, [("truncate", cut)])
        assert failure is None, failure.report()


_dims = st.one_of(
    st.integers(min_value=1, max_value=24),
    st.sampled_from((0, -1, -(2**31), 2**31 - 1, 2**32 - 1, 2**63, 16384, 16385, 100_000, 65535)),
)


@st.composite
def raw_images(draw: st.DrawFn) -> dict:
    """A raw image message with plausible or absurd width / height / step / encoding and a matching or wrong data length."""
    width, height = draw(_dims), draw(_dims)
    enc = draw(st.sampled_from((*RAW_ENCODINGS, "", "rgb16", "nv12", "bayer_rggb16", "\x00")))
    step = draw(st.one_of(st.integers(-2, 128), st.sampled_from((2**32 - 1, width * 3, width * 4, width))))
    good = step * height if 0 < step * height < (1 << 22) else 0
    data_len = draw(st.one_of(st.just(good), st.sampled_from((0, max(good - 1, 0), good + 1)), st.integers(0, 4096)))
    return fuzz.raw_case(
        width, height, step, enc, data_len, as_json=draw(st.booleans()), bigendian=draw(st.integers(0, 1)),
    )


@st.composite
def compressed_images(draw: st.DrawFn, payloads: dict[str, bytes]) -> dict:
    """A CompressedImage message with a flipped, truncated, spliced or re-dimensioned JPEG / PNG payload."""
    payload = payloads[draw(st.sampled_from(sorted(payloads)))]
    ops = draw(
        st.lists(
            st.one_of(
                st.tuples(st.just("dims"), st.integers(0, 3), st.sampled_from((0, 1, 16385, 20000, 65535, 2**32 - 1))),
                st.tuples(st.just("flip"), st.integers(0, len(payload) - 1), st.integers(0, 254)),
                st.tuples(st.just("truncate"), st.integers(0, len(payload) - 1)),
                st.tuples(st.just("splice"), st.integers(0, len(payload)), st.integers(0, 64), st.integers(0, len(payload))),
            ),
            max_size=3,
        )
    )
    fmt = draw(st.sampled_from(fuzz.COMPRESSED_FORMATS))
    return fuzz.compressed_case(payload, ops, fmt, as_json=draw(st.booleans()))


def test_mutated_images_raise_only_decode_errors() -> None:
    """Raw images with wrong lengths or absurd sizes and damaged JPEG / PNG: DecodeError or a valid frame."""
    payloads = fuzz.seed_images()

    @settings(max_examples=IMAGE_EXAMPLES, **_SETTINGS)
    @given(
        case=st.one_of(
            raw_images().map(lambda o: ("image", o)), compressed_images(payloads).map(lambda o: ("compressed_image", o))
        )
    )
    def check(case: tuple[str, dict]) -> None:
        COUNTS["images"] += 1
        kind, obj = case
        failure = fuzz.run_case("image", f"frame_from({kind!r}, {fuzz._short(obj)})", lambda: fuzz.decode_image(kind, obj))
        assert failure is None, failure.report()

    before = COUNTS["images"]
    check()
    assert COUNTS["images"] - before >= IMAGE_EXAMPLES // 2


_cal_value = st.one_of(st.sampled_from(fuzz.CALIBRATION_VALUES), st.floats(allow_nan=True, allow_infinity=True))


def test_mutated_calibration_is_refused_by_problem() -> None:
    """NaN, zero, negative focal lengths and wrong-length K / D: DecodeError, or a CameraModel whose problem() says so."""

    @settings(max_examples=CALIBRATION_EXAMPLES, **_SETTINGS)
    @given(
        k=st.one_of(st.lists(_cal_value, min_size=9, max_size=9), st.lists(_cal_value, max_size=12)),
        d=st.one_of(st.none(), st.lists(_cal_value, max_size=14)),
        size=st.sampled_from((0, -1, 640, 2**32 - 1)),
        model=st.sampled_from(("plumb_bob", "rational_polynomial", "equidistant", "", "fisheye")),
        ros2=st.booleans(),
    )
    def check(k: list[float], d: list[float] | None, size: int, model: str, ros2: bool) -> None:
        COUNTS["calibration"] += 1
        obj = fuzz.calibration_case(k, d, size, size, model, ros2=ros2)
        failure = fuzz.run_case("calibration", f"camera_from({obj!r})", lambda: fuzz.decode_calibration(obj))
        assert failure is None, failure.report()
        if len(k) == 9 and not (math.isfinite(k[0]) and k[0] > 0):
            assert fuzz.decode_calibration(obj) is not None  # an unusable fx is always reported

    before = COUNTS["calibration"]
    check()
    assert COUNTS["calibration"] - before >= CALIBRATION_EXAMPLES // 2


def test_fuzz_driver_runs_for_its_budget(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Check `python -m pedlog.testing.fuzz` counts and reports cases (image and calibration targets, one second)."""
    rc = fuzz.main(["--seconds", "1", "--seed", "7", "--target", "calibration"])
    out = capsys.readouterr().out
    assert "cases (calibration:" in out and "seed 7" in out
    assert rc == 0, out


# Reproducers that the random runs found (seed logs are deterministic: fixed times, fixed encoders).
KNOWN_CASES = [
    # source.py _scan: a footer whose length field is huge is seeked to before it is checked (ValueError)
    ("ros2_jpeg", [("footer_length", 2**63 - 1)]),
    ("ros1_jpeg_plain", [("footer_length", 2**64 - 1)]),
    # source.py _parse: a record body whose string length overflows io.BytesIO.read (OverflowError)
    (
        "ros2_rgb8",
        [("graft", 8, 25, 2), ("word", 129, 2**63 - 1), ("splice", 2939, 219, 2521), ("word", 7238, 14917889710383524054)],
    ),
]


@pytest.mark.parametrize(("name", "ops"), KNOWN_CASES)
def test_known_reproducers(name: str, ops: list[tuple], seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Replay damage cases that once raised something other than PedlogError."""
    folder, data, fields = seeds
    if ops[0][0] == "footer_length":  # the footer's own length field: the last record's bytes 1..9
        footer = next(r for r in fuzz.records(data[name]) if r[0] == 0x02)
        ops = [("field", fields[name].index((footer[1] + 1, 8)), ops[0][1])]
    failure = fuzz.log_case(folder, data, fields, name, ops)
    assert failure is None, failure.report()
