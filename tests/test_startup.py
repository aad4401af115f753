"""Start-up: what `pedlog run` imports, and the deferred imports that keep it light (pedlog.lazyimport).

A plain run on a JPEG log must load none of scipy (filterpy's package imports scipy.stats, scipy.ndimage and
scipy.linalg; scipy.optimize's imports all of scipy.optimize), rerun, pyarrow, pandas, torch, PyAV or matplotlib; a
video log must load PyAV (the lazy import is the one that is taken). Each run is a fresh interpreter: sys.modules of
this test process holds whatever earlier tests imported.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import pattern

from golden import SAMPLE_INTRINSICS, sample_jpegs
from pedlog import lazyimport
from pedlog.review.reader import tracks_table
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.testing.videologs import write_video_protobuf
from pedlog.tracking.smoothing import FILTERPY_DEFERRED
from pedlog.types import CameraModel, Transform

# What a plain `pedlog run` on a JPEG log must not load (top-level names; scipy counts with every submodule).
NOT_ON_A_JPEG_RUN = ("scipy", "rerun", "pyarrow", "pandas", "torch", "av", "matplotlib")

# Run in a fresh interpreter: `pedlog run` through the command line's own main(), then report the loaded modules.
_RUN = """
import json, sys
from pedlog.cli import main
rc = main(sys.argv[1:])
loaded = sorted({m.split(".")[0] for m in sys.modules})
rooms = sorted({".".join(m.split(".")[:2]) for m in sys.modules if m.startswith("pedlog.")})
print(json.dumps({"rc": rc, "loaded": loaded, "rooms": rooms,
                  "scipy": sorted(m for m in sys.modules if m.split(".")[0] == "scipy")}))
"""

# After such a run, in the same interpreter: the filterpy functions that do use scipy, then scipy itself.
_AFTER = """
import numpy as np
import filterpy.common, filterpy.kalman, filterpy.stats
from filterpy.kalman import KalmanFilter
from pedlog import lazyimport

x, mean, cov = np.array([0.3, -1.2]), np.array([0.1, 0.2]), np.array([[2.0, 0.3], [0.3, 0.5]])
got = {"logpdf": float(filterpy.stats.logpdf(x, mean, cov))}
got["q"] = filterpy.common.Q_discrete_white_noise(dim=2, dt=0.1, var=2.0, block_size=3).tolist()
kf = KalmanFilter(dim_x=2, dim_z=1)
kf.x, kf.F, kf.H = np.array([0.0, 1.0]), np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[1.0, 0.0]])
kf.P, kf.R, kf.Q = np.eye(2) * 4.0, np.array([[0.5]]), np.eye(2) * 0.01
kf.predict()
kf.update(np.array([0.4]))
got["log_likelihood"] = float(kf.log_likelihood)
a = np.array([[4.0, 1.0], [2.0, 3.0]])
got["ekf_linalg_inv"] = filterpy.kalman.EKF.linalg.inv(a).tolist()  # a stand-in module, read after the import

import scipy.linalg, scipy.stats
want = {"logpdf": float(scipy.stats.multivariate_normal.logpdf(x, mean, cov))}
q = np.array([[0.25 * 0.1**4, 0.5 * 0.1**3], [0.5 * 0.1**3, 0.1**2]])
want["q"] = (scipy.linalg.block_diag(q, q, q) * 2.0).tolist()
want["log_likelihood"] = float(scipy.stats.multivariate_normal.logpdf(kf.y, np.zeros(1), kf.S))
want["ekf_linalg_inv"] = scipy.linalg.inv(a).tolist()
real = {name: not lazyimport.is_deferred(sys.modules[name]) and hasattr(sys.modules[name], "__file__")
        for name in ("scipy", "scipy.stats", "scipy.linalg", "filterpy.stats")}
real["norm"] = scipy.stats.norm is sys.modules["scipy.stats"].norm and not lazyimport.is_deferred(scipy.stats.norm)
print(json.dumps({"got": got, "want": want, "real": real}))
"""


def _fresh(code: str, *argv: str) -> list[dict]:
    """Run code in a fresh interpreter (this tree's pedlog) and return the JSON lines it printed."""
    proc = subprocess.run([sys.executable, "-c", code, *argv], check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


@pytest.fixture(scope="module")
def people_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ROS 2 JPEG log of the bundled sample's first six frames (real people): detections and tracks."""
    w, h, fx, fy, cx, cy = SAMPLE_INTRINSICS
    cam = CameraModel(w, h, fx, fy, cx, cy, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
    path = tmp_path_factory.mktemp("startup") / "people.mcap"
    write_ros2(path, sample_jpegs(Path(SAMPLE_LOG), 6), cam, encoding="jpeg")
    return path


def test_a_jpeg_run_loads_no_scipy_rerun_arrow_pandas_torch_av_matplotlib(people_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "people.annotated.mcap"
    argv = ["run", str(people_log), "-o", str(out), "--camera-height", "6", "--camera-pitch", "35", "--quiet"]
    (report, after) = _fresh(_RUN + _AFTER, *argv)
    assert report["rc"] == 0
    assert report["scipy"] == [], "scipy came in through filterpy or the tracker"
    assert not set(report["loaded"]) & set(NOT_ON_A_JPEG_RUN), set(report["loaded"]) & set(NOT_ON_A_JPEG_RUN)
    assert {"filterpy", "onnxruntime", "cv2"} <= set(report["loaded"])  # the smoother, the detector, JPEG decoding ran
    unused = {f"pedlog.{room}" for room in ("training", "evaluation", "datasets", "testing", "tools", "batch")}
    assert not unused & set(report["rooms"]) and "pedlog.pipeline" in report["rooms"], report["rooms"]
    # The run had people on tracks with smoothed ranges: the tracker's assignment and the Kalman filters ran.
    rows = tracks_table(out)
    tracked = [r for r in rows if r["track_id"] is not None and r["track_range_m"] is not None
               and math.isfinite(r["track_range_m"])]
    assert len({r["track_id"] for r in tracked}) >= 2 and len({r["log_time_ns"] for r in tracked}) >= 3, rows[:3]

    # After the run, filterpy's functions that use scipy give scipy's own values, and scipy is the real one.
    got, want = after["got"], after["want"]
    assert got.keys() == want.keys()
    for key in got:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12, atol=0, err_msg=key)
    assert all(after["real"].values()), after["real"]


def test_a_video_run_loads_pyav(tmp_path: Path) -> None:
    """PyAV's import is lazy, not gone: a video channel takes it."""
    cam = CameraModel(128, 96, 110.0, 110.0, 63.5, 47.5, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
    mount = Transform("base_footprint", "cam_optical", (0.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5), static=True)
    log = tmp_path / "video.mcap"
    write_video_protobuf(log, [pattern(i, 96, 128) for i in range(6)], cam, frame_id="cam_optical", tf_static=mount,
                         gop=3)
    (report,) = _fresh(_RUN, "run", str(log), "-o", str(tmp_path / "out.mcap"), "--quiet")
    assert report["rc"] == 0
    assert "av" in report["loaded"]
    assert not set(report["loaded"]) & (set(NOT_ON_A_JPEG_RUN) - {"av"})


def test_the_tracker_takes_scipys_own_assignment_without_scipy_optimize() -> None:
    from pedlog.tracking import tracker

    assert tracker._lsap is not None, "scipy.optimize._lsap is not a compiled module: the tracker imports scipy.optimize"
    import scipy.optimize

    assert tracker.linear_sum_assignment is scipy.optimize.linear_sum_assignment
    cost = np.random.default_rng(3).random((4, 6))
    rows, cols = tracker.linear_sum_assignment(cost)
    assert rows.tolist() == [0, 1, 2, 3] and len(set(cols.tolist())) == 4


# -- filterpy's source: what the deferral rests on ------------------------------------------------------------------


def _filterpy_root() -> Path:
    spec = importlib.util.find_spec("filterpy")
    assert spec is not None and spec.submodule_search_locations
    return Path(next(iter(spec.submodule_search_locations)))


def _module_level_uses(tree: ast.Module, names: set[str]) -> list[tuple[int, str]]:
    """Return (line, name) of each read of one of names outside a function body (defaults and decorators count)."""
    hits: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            run_at_def = [*getattr(node, "decorator_list", []), *node.args.defaults,
                          *(d for d in node.args.kw_defaults if d is not None)]
            for child in run_at_def:
                visit(child, in_function)
            for child in node.body if isinstance(node.body, list) else [node.body]:
                visit(child, True)
            return
        if isinstance(node, ast.Name) and node.id in names and isinstance(node.ctx, ast.Load) and not in_function:
            hits.append((node.lineno, node.id))
        for child in ast.iter_child_nodes(node):
            visit(child, in_function)

    visit(tree, False)
    return hits


def _is_deferred(module: str) -> bool:
    return any(module == d or module.startswith(d + ".") for d in FILTERPY_DEFERRED)


def test_filterpy_uses_what_it_imports_from_the_deferred_modules_only_inside_functions() -> None:
    """smoothing.py's reading of filterpy's source, held: the deferral is exact only while this holds."""
    root = _filterpy_root()
    checked = 0
    problems = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] in ("examples", "stats") or "tests" in rel.parts:
            continue  # examples are never imported; filterpy.stats is itself deferred
        tree = ast.parse(path.read_text(), filename=str(path))
        bound: set[str] = set()
        for node in tree.body:  # module-level imports (a function's own imports run when it does)
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "scipy":
                        assert _is_deferred(alias.name), f"{rel}: imports {alias.name}, not in FILTERPY_DEFERRED"
                        bound.add(alias.asname or alias.name.split(".")[0])
            elif isinstance(node, ast.ImportFrom) and node.module and _is_deferred(node.module):
                for alias in node.names:
                    assert alias.name != "*", f"{rel}: `from {node.module} import *` (a stand-in has no names to give)"
                    bound.add(alias.asname or alias.name)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "scipy":
                problems.append(f"{rel}: imports from {node.module}, which is not deferred")
        if bound:
            checked += 1
            problems += [f"{rel}:{line}: uses {name} at import time" for line, name in _module_level_uses(tree, bound)]
    assert not problems, "\n".join(problems)
    assert checked >= 10  # the kalman, common, discrete_bayes and hinfinity modules that import scipy or filterpy.stats


def test_the_source_check_finds_a_module_level_use(tmp_path: Path) -> None:
    """The checker itself: filterpy.stats's probe of scipy at import time is the kind of use it must report."""
    src = textwrap.dedent("""
        from scipy.stats import multivariate_normal
        try:
            multivariate_normal.logpdf(1, 1, 1, allow_singular=True)
        except TypeError:
            pass
        def f(x, g=multivariate_normal):
            return multivariate_normal.pdf(x)
    """)
    assert _module_level_uses(ast.parse(src), {"multivariate_normal"}) == [(4, "multivariate_normal"),
                                                                             (7, "multivariate_normal")]


# -- pedlog.lazyimport on a library of its own ------------------------------------------------------------------------


def _package(root: Path, name: str, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / name / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


HEAVY_FILES = {
    "__init__.py": "import os\nos.environ['HEAVYPKG_IMPORTS'] = str(int(os.environ.get('HEAVYPKG_IMPORTS', '0')) + 1)\n",
    "sub.py": "SCALE = 3\ndef triple(x):\n    return SCALE * x\nclass Error(Exception):\n    pass\n",
}


def _lazy_code() -> str:
    return textwrap.dedent("""
        import json, os, sys
        sys.path.insert(0, sys.argv[1])
        from pedlog.lazyimport import deferred_imports, is_deferred
        with deferred_imports(("heavypkg", "heavypkg.sub")):
            import lightlib
        after_import = "heavypkg" in sys.modules or "HEAVYPKG_IMPORTS" in os.environ
        value = lightlib.use(5)
        import copy, pickle
        import heavypkg.sub
        assert copy.deepcopy(lightlib.triple) is heavypkg.sub.triple  # a proxy copies as what it stands for
        assert pickle.loads(pickle.dumps(lightlib.triple)) is heavypkg.sub.triple
        print(json.dumps({"after_import": after_import, "value": value,
                           "imports": int(os.environ.get("HEAVYPKG_IMPORTS", "0")),
                           "real": not is_deferred(sys.modules["heavypkg.sub"]) and heavypkg.sub.SCALE == 3,
                           "caught": lightlib.catch()}))
    """)


LIGHTLIB = {
    "__init__.py": """
        import heavypkg.sub as sub
        from heavypkg.sub import triple
        def use(x):
            return triple(x) + sub.SCALE
        def catch():
            try:
                raise sub.Error("x")
            except sub.Error:
                return True
    """,
}


def test_deferred_imports_defer_until_first_use_then_give_the_real_module(tmp_path: Path) -> None:
    _package(tmp_path, "heavypkg", HEAVY_FILES)
    _package(tmp_path, "lightlib", LIGHTLIB)
    (r,) = _fresh(_lazy_code(), str(tmp_path))
    assert r == {"after_import": False, "value": 18, "imports": 1, "real": True, "caught": True}


def test_a_deferred_name_used_while_importing_ends_the_deferral_and_stays_right(tmp_path: Path) -> None:
    _package(tmp_path, "heavypkg", HEAVY_FILES)
    eager = dict(LIGHTLIB)
    eager["__init__.py"] = textwrap.dedent(LIGHTLIB["__init__.py"]) + "AT_IMPORT = triple(2)  # a use while importing\n"
    _package(tmp_path, "lightlib", eager)
    (r,) = _fresh(_lazy_code(), str(tmp_path))
    assert r == {"after_import": True, "value": 18, "imports": 1, "real": True, "caught": True}


def test_deferred_imports_leave_an_imported_module_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    import json as real_json

    with lazyimport.deferred_imports(("json", "json.decoder")):
        assert sys.modules["json"] is real_json
        import json.decoder

    assert not lazyimport.is_deferred(json.decoder)
    assert "definitely_not_a_module_xyz" not in sys.modules
    with lazyimport.deferred_imports(("definitely_not_a_module_xyz",)):
        assert lazyimport.is_deferred(sys.modules["definitely_not_a_module_xyz"])
    assert "definitely_not_a_module_xyz" not in sys.modules


def test_extension_alone_finds_compiled_modules_only() -> None:
    assert lazyimport.extension_alone("json.nothing_of_that_name") is None
    assert lazyimport.extension_alone("no_such_top_level_package_xyz._c") is None
    assert lazyimport.extension_alone("json.decoder") is sys.modules["json.decoder"]  # imported already: that one
