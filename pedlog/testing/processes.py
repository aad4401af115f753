"""Run a command in a child process and measure it from a small wrapper: its wall time, CPU time and peak memory.

The peak is getrusage(RUSAGE_CHILDREN).ru_maxrss read in a wrapper process that only starts the command and waits:
the largest resident set of the command and of every process it waited for (the rerun child). A wrapper, because
Linux carries a forking process's peak over into its child's ru_maxrss across exec, so measured straight from a big
parent (the benchmark, pytest) the parent's own memory would be counted. With several processes alive at once (a
pool of workers) it is the largest one's peak, not their sum. Used by the memory tests and `pedlog bench`.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass

_MARK = "PEDLOG_MEASURED"
_WRAPPER = (
    "import json, resource, subprocess, sys, time\n"
    "t0 = time.perf_counter()\n"
    "rc = subprocess.run(sys.argv[1:]).returncode\n"
    "wall = time.perf_counter() - t0\n"
    "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    f"print({_MARK!r}, json.dumps({{'rc': rc, 'wall': wall, 'cpu': r.ru_utime + r.ru_stime, 'kb': r.ru_maxrss}}),\n"
    "      flush=True)\n"
)


@dataclass(frozen=True)
class Measured:
    """What a measured command did: its exit status and output, and what it took."""

    returncode: int
    stdout: str  # without the wrapper's line
    stderr: str
    wall_s: float  # from just before the command's launch to its exit (the wrapper's start-up not included)
    cpu_s: float  # user + system seconds of the command and of the processes it waited for
    peak_rss_kb: int  # the largest resident set among them (KiB)


def run_measured(argv: Sequence[str], *, timeout: float | None = None) -> Measured:
    """Run argv (a full command line) under the wrapper; return what it did and took."""
    p = subprocess.run([sys.executable, "-c", _WRAPPER, *argv], capture_output=True, text=True, timeout=timeout,
                       check=False, stdin=subprocess.DEVNULL)
    m = re.search(rf"^{_MARK} (.*)$", p.stdout, re.MULTILINE)
    if m is None:
        msg = f"the measuring wrapper printed no figures (exit status {p.returncode}): {p.stderr.strip()[-500:]}"
        raise RuntimeError(msg)
    fig = json.loads(m.group(1))
    return Measured(
        returncode=fig["rc"], stdout=p.stdout[: m.start()] + p.stdout[m.end() + 1 :], stderr=p.stderr,
        wall_s=fig["wall"], cpu_s=fig["cpu"], peak_rss_kb=fig["kb"],
    )
