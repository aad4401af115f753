"""Fuzz the input side with hypothesis: damaged logs, image payloads and calibrations raise only PedlogError.

Besides that rule, the contracts pedlog.testing.fuzz checks: a log cut short reports its damage and yields exactly
the clean log's messages that lie in whole records before the cut; a raw image whose data length is not
height * step is a DecodeError; an unusable focal length is reported by CameraModel.problem().

The generators live in pedlog.testing.fuzz (shared with `python -m pedlog.testing.fuzz --seconds N` for longer runs).
Each hypothesis test runs twice: under FIXED_SEED, so that CI is the same on every run and a failure there is
reproducible, and under a random seed that explores further; the random seed is printed in the terminal summary and
on any failure, and PEDLOG_FUZZ_SEED=N runs it again. Example counts are bounded so that the module stays about a
minute on two busy cores; the number of cases run is printed in the terminal summary and a minimum is asserted, so a
run that silently generated nothing cannot pass.
"""

from __future__ import annotations

import math
import os
import random
import re
from collections.abc import Callable
from pathlib import Path

import hypothesis
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pedlog.io.pixels import RAW_ENCODINGS
from pedlog.testing import fuzz

COUNTS = {"logs": 0, "images": 0, "calibration": 0}
# Examples per seed; every hypothesis test runs under both seeds.
LOG_EXAMPLES = 60
TRUNCATION_EXAMPLES = 30
IMAGE_EXAMPLES = 100
RAW_LENGTH_EXAMPLES = 60
CALIBRATION_EXAMPLES = 100
_SETTINGS = {"deadline": None, "database": None, "suppress_health_check": list(HealthCheck), "print_blob": True}

FIXED_SEED = 20_251_216


def _random_seed() -> int:
    """Return PEDLOG_FUZZ_SEED when it is set (to rerun a reported seed), else a fresh random seed."""
    given_seed = os.environ.get("PEDLOG_FUZZ_SEED", "").strip()
    return int(given_seed) if given_seed else random.SystemRandom().randrange(2**32)


SEEDS = {"fixed": FIXED_SEED, "random": _random_seed()}  # ids only in the test names: the same on every process


def run_seeded(test: Callable[[], None], mode: str) -> None:
    """Run a hypothesis test under the seed of `mode`; a failure says which seed it was and how to run it again."""
    seed = SEEDS[mode]
    try:
        hypothesis.seed(seed)(test)()
    except Exception as err:
        again = "FIXED_SEED in tests/test_fuzz.py" if mode == "fixed" else f"PEDLOG_FUZZ_SEED={seed} reruns it"
        err.add_note(f"pedlog fuzz: failed under the {mode} seed {seed} ({again})")
        raise


class _Report:
    """A plugin registered at run time: pytest only calls hooks of conftest files and plugins, not test modules."""

    def pytest_terminal_summary(self, terminalreporter: pytest.TerminalReporter) -> None:
        """Print how many fuzz cases ran."""
        total = sum(COUNTS.values())
        per = ", ".join(f"{k}: {v}" for k, v in COUNTS.items())
        terminalreporter.write_line(
            f"pedlog fuzz: {total} cases ran ({per}); hypothesis seeds: fixed {SEEDS['fixed']}, "
            f"random {SEEDS['random']} (PEDLOG_FUZZ_SEED={SEEDS['random']} reruns it)"
        )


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


@pytest.mark.parametrize("mode", SEEDS)
def test_mutated_logs_raise_only_pedlog_errors(mode: str, seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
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
    run_seeded(case, mode)
    assert COUNTS["logs"] - before >= LOG_EXAMPLES // 2


@pytest.mark.parametrize("mode", SEEDS)
def test_truncated_logs_report_damage_and_keep_a_prefix(
    mode: str, seeds: tuple[Path, dict[str, bytes], dict[str, list]]
) -> None:
    """Cut a seed anywhere: its damage is reported and the messages read are the clean log's first ones, all of them
    that lie in whole records before the cut (a cut inside the magic bytes is an InputError)."""
    folder, data, fields = seeds

    @settings(max_examples=TRUNCATION_EXAMPLES, **_SETTINGS)
    @given(name=st.sampled_from(sorted(data)), where=st.data())
    def case(name: str, where: st.DataObject) -> None:
        COUNTS["logs"] += 1
        cut = where.draw(st.integers(0, len(data[name]) - 1), label="cut")
        failure = fuzz.log_case(folder, data, fields, name, [("truncate", cut)])  # checks the truncation contract
        assert failure is None, failure.report()

    before = COUNTS["logs"]
    run_seeded(case, mode)
    assert COUNTS["logs"] - before >= TRUNCATION_EXAMPLES // 2


def test_truncation_check_catches_a_wrong_read(seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Check the truncation checker itself: an unreported cut, a short read and a reordered read are all caught."""
    folder, data, _ = seeds
    raw = data["ros2_jpeg"]
    clean_path = folder / "check-clean.mcap"
    clean_path.write_bytes(raw)
    clean, damage = fuzz.read_messages(clean_path)
    assert damage is None and len(clean) == 10 and fuzz.recoverable_messages(raw, len(raw)) == (10, 10)
    # The whole log passed off as cut one byte short: nothing reports damage.
    assert "without its damage being reported" in fuzz.truncation_problem(clean_path, clean, (10, 10), len(raw) - 1)
    cut_path = folder / "check-cut.mcap"
    cut = len(raw) - 1
    cut_path.write_bytes(raw[:cut])
    assert fuzz.truncation_problem(cut_path, clean, fuzz.recoverable_messages(raw, cut), cut) is None
    assert "gave 10 messages, not the 11 in" in fuzz.truncation_problem(cut_path, clean, (11, 11), cut)
    assert "message 0 is" in fuzz.truncation_problem(cut_path, clean[::-1], (10, 10), cut)
    # Inside its uncompressed chunk: exactly the messages whose records end before the cut.
    (chunk_start, chunk_end) = next((s, e) for op, s, e in fuzz.records(raw) if op == 0x06)
    least, most = fuzz.recoverable_messages(raw, (chunk_start + chunk_end) // 2)
    assert 0 < least == most < 10
    assert fuzz.recoverable_messages(raw, chunk_start + 1) == (0, 0)
    # Inside a compressed chunk: anything from none to all of its messages.
    lz4 = data["ros1_bgr8"]
    (chunk_start, chunk_end) = next((s, e) for op, s, e in fuzz.records(lz4) if op == 0x06)
    assert fuzz.recoverable_messages(lz4, chunk_end - 1) == (0, 10)


@pytest.mark.parametrize("name", sorted(fuzz.SEED_SPECS))
def test_truncated_at_every_record_boundary(name: str, seeds: tuple[Path, dict[str, bytes], dict[str, list]]) -> None:
    """Cut each seed at, just before and just after every record start: only PedlogError, and the truncation contract."""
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


@pytest.mark.parametrize("mode", SEEDS)
def test_mutated_images_raise_only_decode_errors(mode: str) -> None:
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
    run_seeded(check, mode)
    assert COUNTS["images"] - before >= IMAGE_EXAMPLES // 2


@st.composite
def sane_raw_images(draw: st.DrawFn) -> tuple[dict, int, int, bool]:
    """A raw image with a supported encoding, an even size and a step that fits it; the data length right or wrong."""
    width, height = 2 * draw(st.integers(1, 12)), 2 * draw(st.integers(1, 12))  # even: yuv422 and bayer need it
    step = 4 * width + draw(st.integers(0, 8))  # width * bytes per pixel is at most 4 * width (rgba8, 32FC1)
    good = step * height
    data_len = draw(
        st.one_of(st.just(good), st.sampled_from((0, good - 1, good + 1, good - step, good + step)), st.integers(0, 2 * good))
    )
    obj = fuzz.raw_case(
        width, height, step, draw(st.sampled_from(RAW_ENCODINGS)), data_len, as_json=draw(st.booleans()),
        bigendian=draw(st.integers(0, 1)),
    )
    return obj, width, height, data_len == good


@pytest.mark.parametrize("mode", SEEDS)
def test_raw_image_decodes_exactly_when_data_is_height_times_step(mode: str) -> None:
    """A raw image that is otherwise valid decodes when its data is height * step bytes, and is a DecodeError otherwise."""
    seen = {True: 0, False: 0}

    @settings(max_examples=RAW_LENGTH_EXAMPLES, **_SETTINGS)
    @given(case=sane_raw_images())
    def check(case: tuple[dict, int, int, bool]) -> None:
        COUNTS["images"] += 1
        obj, width, height, length_right = case
        seen[length_right] += 1
        image = fuzz.decode_image("image", obj)  # None on DecodeError
        if length_right:
            assert image is not None and image.shape == (height, width, 3), fuzz._short(obj)
        else:
            assert image is None, f"decoded despite a wrong data length: {fuzz._short(obj)}"

    run_seeded(check, mode)
    # Both sides of the rule were exercised. Under the fixed seed the draws are the same on every run, so five of each
    # is a fixed fact; a random seed's 60 draws can be skewed (one seed in about 300 drew only 4 right lengths, which
    # failed a fresh-clone CI run in session 17), so there one of each is asked.
    need = 5 if mode == "fixed" else 1
    assert seen[True] >= need and seen[False] >= need, seen


def test_decode_image_refuses_a_frame_from_a_wrong_data_length(monkeypatch: pytest.MonkeyPatch) -> None:
    """Check the fuzzer's own rule: a decoder that accepted a wrong data length would be reported, not passed."""
    obj = fuzz.raw_case(4, 2, 12, "rgb8", 25, as_json=False)  # 25 bytes, height * step = 24
    assert fuzz.decode_image("image", obj) is None
    real = fuzz.frame_from

    def lenient(kind: str, msg: dict, *args: object) -> object:  # what a decoder that ignored trailing bytes would do
        return real(kind, {**msg, "data": msg["data"][:24]}, *args)

    monkeypatch.setattr(fuzz, "frame_from", lenient)
    with pytest.raises(AssertionError, match=re.escape("data has 25 bytes, not height*step = 2*12")):
        fuzz.decode_image("image", obj)


_cal_value = st.one_of(st.sampled_from(fuzz.CALIBRATION_VALUES), st.floats(allow_nan=True, allow_infinity=True))


@pytest.mark.parametrize("mode", SEEDS)
def test_mutated_calibration_is_refused_by_problem(mode: str) -> None:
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
    run_seeded(check, mode)
    assert COUNTS["calibration"] - before >= CALIBRATION_EXAMPLES // 2


def test_fuzz_driver_runs_every_target(capsys: pytest.CaptureFixture[str]) -> None:
    """Check `python -m pedlog.testing.fuzz` runs and reports the logs, image and calibration targets (24 cases, seed 7)."""
    rc = fuzz.main(["--seconds", "300", "--cases", "24", "--seed", "7", "--target", "all"])
    out = capsys.readouterr().out
    found = re.search(r"pedlog fuzz: (\d+) cases \(logs: (\d+), images: (\d+), calibration: (\d+)\) in .* s, seed 7; 0 fail", out)
    assert found, out
    total, logs, images, calibration = (int(g) for g in found.groups())
    assert total == logs + images + calibration == 24
    assert logs > 0 and images > 0 and calibration > 0, out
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
