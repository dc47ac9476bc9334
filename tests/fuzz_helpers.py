"""Helpers of the fuzz and fault suite (``tests/test_fuzz.py``, ``tests/test_faults.py``).

* :func:`run_cli` runs ``damagemap ARGS`` in a subprocess under a memory cap
  (``RLIMIT_AS``) and a timeout, optionally with structure from motion replaced by the
  nadir test double of ``tests/test_run_resume.py`` and with a SIGKILL hook;
  :func:`assert_clean_exit` checks the suite's invariant on its result.
* :func:`outputs_snapshot` is what a user reads of a run, normalised (features sorted,
  coordinates rounded to 1e-6 m in the GeoPackage, ~1e-6 m in the WGS84 GeoJSON), so a
  resumed run can be compared with a clean one.
* :func:`tree_digest` (from ``helpers``) fingerprints an input folder (names + sha256) to
  prove nothing in it changed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from helpers import tree_digest as tree_digest  # re-exported for the fuzz and fault tests

TESTS = Path(__file__).resolve().parent
SRC = TESTS.parent / "src"

#: Address-space cap of every CLI subprocess (torch + GDAL + pycolmap fit well under it).
MEMORY_CAP = 4 << 30
#: Wall-clock limit of one CLI subprocess (a hang fails the test instead of the suite).
CLI_TIMEOUT_S = 240.0

#: Environment variables of the kill hook (read by :data:`BOOT` in the subprocess).
KILL_ENV = "DAMAGEMAP_TEST_KILL"  # "STAGE:INDEX": SIGKILL at the INDEX-th write event of STAGE
CENSUS_ENV = "DAMAGEMAP_TEST_CENSUS"  # path: write {stage: number of write events} there
#: Resource caps of the subprocess (bytes), applied by :data:`BOOT` before anything else runs.
AS_LIMIT_ENV = "DAMAGEMAP_TEST_RLIMIT_AS"
FSIZE_LIMIT_ENV = "DAMAGEMAP_TEST_RLIMIT_FSIZE"
HOLD_ENV = (
    "DAMAGEMAP_TEST_HOLD"  # "STAGE:READY:RELEASE": pause at STAGE's start until RELEASE exists
)

#: The subprocess' entry point: the production CLI, with optional test doubles installed.
BOOT = textwrap.dedent(
    """
    import json, os, resource, signal, sys, time
    from pathlib import Path
    # Resource caps are set here, in the child, not by a preexec_fn: a preexec_fn runs Python
    # between fork and exec and can deadlock when another test thread holds a lock at the fork.
    memory, fsize = os.environ.pop({as_env!r}, ""), os.environ.pop({fsize_env!r}, "")
    if memory:
        resource.setrlimit(resource.RLIMIT_AS, (int(memory), int(memory)))
    if fsize:
        # A full disk as the kernel reports it (EFBIG), not as a signal that kills.
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(fsize), int(fsize)))
    sys.path[:0] = [{src!r}, {tests!r}]
    nadir = sys.argv[1] == "nadir"
    args = sys.argv[2:]
    if nadir:
        import damagemap.georeference
        from test_run_resume import nadir_georeference
        damagemap.georeference.georeference = nadir_georeference
    kill, census, hold = os.environ.get({kill!r}), os.environ.get({census!r}), os.environ.get({hold!r})
    if kill or census or hold:
        import damagemap.pipeline as pipeline, damagemap.workdir as workdir
        state = {{"stage": None, "counts": {{}}}}
        kill_stage, _, kill_index = (kill or "::").partition(":")

        def event(what):
            stage = state["stage"]
            if stage is None:
                return
            n = state["counts"].get(stage, 0)
            state["counts"][stage] = n + 1
            if kill and stage == kill_stage and n == int(kill_index):
                os.kill(os.getpid(), signal.SIGKILL)

        real_run_stage, real_tmp, real_replace, real_fsync = (
            pipeline.run_stage, workdir._tmp_beside, os.replace, os.fsync)

        def run_stage(work, stage, *a, **k):
            state["stage"] = stage
            if hold:
                h_stage, ready, release = hold.split(":", 2)
                if stage == h_stage:
                    Path(ready).write_text("ready")
                    while not Path(release).exists():
                        time.sleep(0.05)
            try:
                return real_run_stage(work, stage, *a, **k)
            finally:
                state["stage"] = None

        def tmp_beside(target):
            path = real_tmp(target)
            event("temporary")
            return path

        def replace(a, b, **k):
            real_replace(a, b, **k)
            event("replace")

        def fsync(fd):
            real_fsync(fd)
            event("fsync")

        pipeline.run_stage, workdir._tmp_beside, os.replace, os.fsync = (
            run_stage, tmp_beside, replace, fsync)
        if census:
            import atexit
            atexit.register(lambda: Path(census).write_text(json.dumps(state["counts"])))
    from damagemap.cli import main
    sys.argv = ["damagemap", *args]
    main()
    """
).format(
    src=str(SRC),
    tests=str(TESTS),
    kill=KILL_ENV,
    census=CENSUS_ENV,
    hold=HOLD_ENV,
    as_env=AS_LIMIT_ENV,
    fsize_env=FSIZE_LIMIT_ENV,
)


def _limits(memory: int | None, fsize: int | None) -> dict[str, str]:
    """The environment entries that make :data:`BOOT` cap the child's memory and file size."""
    caps = {}
    if memory is not None:
        caps[AS_LIMIT_ENV] = str(memory)
    if fsize is not None:
        caps[FSIZE_LIMIT_ENV] = str(fsize)
    return caps


def cli_argv(args: Sequence[str | os.PathLike[str]], nadir: bool = False) -> list[str]:
    return [sys.executable, "-c", BOOT, "nadir" if nadir else "plain", *map(str, args)]


def run_cli(
    args: Sequence[str | os.PathLike[str]],
    *,
    nadir: bool = False,
    env: dict[str, str] | None = None,
    timeout: float = CLI_TIMEOUT_S,
    memory: int | None = MEMORY_CAP,
    fsize: int | None = None,
    cwd: Path | None = None,
) -> subprocess.CompletedProcess[str]:
    """``damagemap ARGS`` in a subprocess under a memory cap; a hang fails the calling test."""
    full_env = {**os.environ, "PYTHONHASHSEED": "0", **(env or {}), **_limits(memory, fsize)}
    try:
        return subprocess.run(
            cli_argv(args, nadir),
            capture_output=True,
            text=True,
            errors="replace",
            env=full_env,
            timeout=timeout,
            cwd=cwd,
        )
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(
            f"damagemap {' '.join(map(str, args))} hung (> {timeout:.0f} s)"
        ) from exc


def popen_cli(
    args: Sequence[str | os.PathLike[str]],
    *,
    nadir: bool = False,
    env: dict[str, str] | None = None,
) -> subprocess.Popen[str]:
    full_env = {**os.environ, "PYTHONHASHSEED": "0", **(env or {}), **_limits(MEMORY_CAP, None)}
    return subprocess.Popen(
        cli_argv(args, nadir),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        errors="replace",
        env=full_env,
    )


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("damagemap: error:")]


def assert_clean_exit(proc: subprocess.CompletedProcess[str], what: str = "") -> int:
    """The invariant: exit 0, or exit 2 with exactly one ``damagemap: error:`` line; never a
    traceback or a signal. Returns the exit status."""
    tail = f"{what}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.returncode >= 0, f"killed by signal {-proc.returncode} {tail}"
    assert "Traceback" not in proc.stderr, f"traceback {tail}"
    assert proc.returncode in (0, 2), f"exit status {proc.returncode} {tail}"
    if proc.returncode == 2:
        lines = error_lines(proc.stderr)
        assert len(lines) == 1, f"expected one error line, got {lines} {tail}"
        assert lines[0] == proc.stderr.strip().splitlines()[-1], f"error not last {tail}"
    return proc.returncode


def assert_one_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit 2 with one error line (containing every ``needle``, case-insensitively)."""
    assert assert_clean_exit(proc) == 2, f"expected exit 2, got 0; stdout:\n{proc.stdout[-2000:]}"
    line = error_lines(proc.stderr)[0]
    for needle in needles:
        assert needle.lower() in line.lower(), f"{needle!r} not in {line!r}"
    return line


# -- snapshots ------------------------------------------------------------------------------


def _round(value: Any, decimals: int) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) else round(value, decimals)
    if isinstance(value, list | tuple):
        return [_round(v, decimals) for v in value]
    if isinstance(value, dict):
        return {k: _round(v, decimals) for k, v in value.items()}
    return value


def normalized_geojson(path: Path) -> list[str]:
    """Features of a GeoJSON file, coordinates rounded to 11 decimals of a degree (< 1e-6 m),
    as sorted canonical JSON strings (the order of features is not part of the contract)."""
    data = json.loads(path.read_text(encoding="utf-8"))
    feats = []
    for f in data.get("features", []):
        geom = f.get("geometry")
        if geom is not None:
            geom = {**geom, "coordinates": _round(geom.get("coordinates"), 11)}
        feats.append(
            json.dumps({"geometry": geom, "properties": f.get("properties")}, sort_keys=True)
        )
    return sorted(feats)


def outputs_snapshot(out: Path) -> dict[str, Any]:
    """Everything a user reads of a finished run, minus wall-clock timings."""
    import pyogrio
    import shapely

    from damagemap.gis import read_vector
    from damagemap.workdir import WorkDir

    work = WorkDir(out, create=False)
    snap: dict[str, Any] = {}
    for path in (
        work.images_geojson,
        work.footprints_geojson,
        work.damage_geojson,
        work.damage_footprints_geojson,
        work.damage_points_geojson,
    ):
        snap[path.name] = normalized_geojson(path)
    snap["detections"] = json.loads(work.detections_json.read_text())["images"]
    if work.evaluation_json.exists():
        snap["evaluation"] = json.loads(work.evaluation_json.read_text())
        snap["evaluation.md"] = work.evaluation_md.read_text()
    report = json.loads(work.report_json.read_text())
    report.pop("timings_s", None)
    report.get("localize", {}).pop("problems", None)
    snap["report"] = report
    for name, _ in pyogrio.list_layers(work.gpkg):
        data = read_vector(work.gpkg, layer=str(name))
        rows = []
        for i, g in enumerate(data.geometries):
            wkt = None if g is None else shapely.to_wkt(g, rounding_precision=6)
            attrs = {k: _round(col[i], 6) for k, col in data.columns.items()}
            rows.append(json.dumps({"wkt": wkt, "attrs": attrs}, sort_keys=True, default=str))
        snap[f"gpkg:{name}"] = sorted(rows)
    snap["masks"] = sorted(p.name for p in work.masks_dir.glob("*.png"))
    snap["map.html"] = work.map_html.is_file()
    return snap


def long_run() -> bool:
    return os.environ.get("HYPOTHESIS_PROFILE") == "long"


def budget(fast: int, long: int | None = None) -> Any:
    """Hypothesis settings with ``fast`` examples in ``make test`` (fixed seed) and ``long``
    (default 20x) under HYPOTHESIS_PROFILE=long."""
    from hypothesis import settings

    return settings(max_examples=(long or 20 * fast) if long_run() else fast)


def invoke_in_process(args: Sequence[str | os.PathLike[str]]) -> subprocess.CompletedProcess[str]:
    """``damagemap ARGS`` through click's CliRunner (no import cost per case), as a
    CompletedProcess: an exception that escaped the CLI becomes a traceback on stderr."""
    import traceback

    from click.testing import CliRunner

    from damagemap.cli import cli

    res = CliRunner().invoke(cli, [str(a) for a in args])
    stderr = res.stderr
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        assert res.exc_info is not None
        stderr += "".join(traceback.format_exception(*res.exc_info))
    return subprocess.CompletedProcess(list(map(str, args)), res.exit_code, res.stdout, stderr)
