"""Run the tests marked `vcan` on a real SocketCAN vcan0: natively if the host has vcan, else in UML.

What `make test` runs after the fast suite (tools/run_tests.py).  One pytest session for all vcan
tests (UML boots once); the tests that failed there run once more in a fresh session, and only a test
failing twice fails (`_once_more`, both outcomes printed).  Ends with a line like
`7 vcan tests passed on vcan0 (user-mode linux)`.
In CI (CI=true) a vcan test that did not run (skipped, missing, harness failure) is a failure;
outside CI a missing UML prints a clear skip message and exits 0.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tools.vcan import harness  # noqa: E402

CHANNEL = "vcan0"
SECOND_CHANNEL = "vcan1"   # the second bus of the two-bus tests (the guest brings up both)


@dataclass
class Tally:
    """Outcome counts of one pytest session, from its junit XML, plus recorded measurements."""

    passed: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    properties: list[tuple[str, str, str]] = field(default_factory=list)  # (test, name, value)


def in_ci() -> bool:
    """True when CI=true (or 1/yes)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def collect_vcan_tests(pytest_args: Sequence[str]) -> list[str]:
    """Node ids of the tests marked vcan, collected on the host (the list the guest must run)."""
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "--collect-only", "--continue-on-collection-errors",
         "-p", "no:cacheprovider", "-m", "vcan", *pytest_args],
        cwd=ROOT, capture_output=True, text=True,
    )
    ids = [line.strip() for line in proc.stdout.splitlines() if "::" in line and not line.startswith((" ", "ERROR"))]
    if proc.returncode not in (0, 5):
        tail = " | ".join((proc.stdout + proc.stderr).strip().splitlines()[-3:])
        if not ids:
            raise harness.HarnessError(f"collecting vcan tests failed (pytest exit {proc.returncode}): {tail}")
        print(f"vcan: warning: collection errors outside the vcan tests (pytest exit {proc.returncode}): {tail}")
    return ids


def read_junit(path: Path) -> Tally:
    """Per-test outcomes from a pytest junit XML file."""
    tally = Tally()
    root = ET.parse(path).getroot()
    for case in root.iter("testcase"):
        name = case_node_id(case.get("file", ""), case.get("classname", ""), case.get("name", ""))
        for prop in case.iter("property"):
            tally.properties.append((case.get("name", ""), prop.get("name", ""), prop.get("value", "")))
        if case.find("failure") is not None or case.find("error") is not None:
            tally.failed.append(name)
        elif case.find("skipped") is not None:
            tally.skipped.append(name)
        else:
            tally.passed.append(name)
    return tally


def case_node_id(file: str, classname: str, name: str) -> str:
    """A junit (xunit1) test case as a pytest node id `tests/test_mod.py::Class::test_x[param]`."""
    module = file.removesuffix(".py").replace("/", ".")
    rest = classname[len(module):].lstrip(".") if classname.startswith(module) else ""
    return "::".join([file, *rest.split(".")] if rest else [file]) + "::" + name


def pytest_command(junit: Path, pytest_args: Sequence[str]) -> list[str]:
    """The pytest invocation for the vcan session (same inside the guest and natively)."""
    return [sys.executable, "-m", "pytest", "-q", "-m", "vcan", "-p", "no:cacheprovider",
            f"--junitxml={junit}", "-o", "junit_family=xunit1", *pytest_args]


def session_args(pytest_args: Sequence[str], expected: Sequence[str]) -> list[str]:
    """pytest arguments for the session: without explicit paths, only the files holding vcan tests.

    Collecting the whole suite inside UML would import every test module (numba and all) on the
    guest's one slow CPU for nothing.
    """
    if any(not a.startswith("-") for a in pytest_args):
        return list(pytest_args)
    files = list(dict.fromkeys(n.split("::", 1)[0] for n in expected))
    return [*pytest_args, *files]


def guest_env() -> dict[str, str]:
    """Environment for the tests: where the bus is, and CI passed through."""
    env = {"CDPR_CAN_INTERFACE": "socketcan", "CDPR_CAN_CHANNEL": CHANNEL, "PYTHONDONTWRITEBYTECODE": "1",
           "PY_COLORS": "0"}
    for key in ("CI", "PYTEST_ADDOPTS", "HYPOTHESIS_PROFILE"):
        if key in os.environ:
            env[key] = os.environ[key]
    return env


def run(pytest_args: Sequence[str], force_uml: bool, mem_mb: int, timeout_s: float) -> int:
    """Pick native or UML, run the session, print the summary line; return the exit code."""
    ci = in_ci()
    expected = collect_vcan_tests(pytest_args)
    if not expected:
        print(f"vcan: no tests marked vcan{' (CI: failure)' if ci else ''}")
        return 1 if ci else 0
    native = not force_uml and harness.native_vcan(CHANNEL) and harness.native_vcan(SECOND_CHANNEL)
    if not native and harness.find_uml() is None:
        msg = (f"vcan: {len(expected)} vcan tests not run: host kernel has no vcan and linux.uml is missing "
               f"(install Debian's user-mode-linux)")
        print(msg + (" -- CI: failure" if ci else " -- skipped"))
        print(f"0 vcan tests passed, {len(expected)} did not run on {CHANNEL} (no user-mode linux)")
        return 1 if ci else 0
    session = _session(session_args(pytest_args, expected), native, len(expected), mem_mb, timeout_s, ci)
    if isinstance(session, int):
        return session
    tally, rc, boot = session
    if tally.failed:   # once more in a fresh guest (`_once_more`)
        tally, rc = _once_more(tally, pytest_args, native, mem_mb, timeout_s, ci)
    return summarise(tally, expected, rc, "native" if native else "user-mode linux", boot, ci)


def _session(args: Sequence[str], native: bool, count: int, mem_mb: int, timeout_s: float,
             ci: bool) -> tuple[Tally, int, float | None] | int:
    """One pytest session of `args` (natively or in a fresh UML boot): (tally, pytest exit, boot s), or the
    exit code where the harness failed or pytest wrote no report (said)."""
    where = "native" if native else "user-mode linux"
    scratch = ROOT / ".vcan"  # inside the workspace: writable in the guest too (gitignored)
    scratch.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="junit-", dir=scratch) as tmp:
        junit = Path(tmp) / "vcan.xml"
        cmd = pytest_command(junit, args)
        boot = None
        if native:
            rc = subprocess.call(cmd, cwd=ROOT, env=dict(os.environ, **guest_env()))
        else:
            print(f"vcan: booting user-mode linux for {count} vcan tests", flush=True)
            try:
                result = harness.run_in_uml(cmd, cwd=ROOT, env=guest_env(), rw_dirs=[ROOT],
                                            mem_mb=mem_mb, timeout_s=timeout_s)
            except harness.HarnessError as exc:
                print(f"vcan: harness failed: {exc}")
                print(f"0 vcan tests passed on {CHANNEL} ({where}): harness failed")
                return 1 if ci else 3
            rc, boot = result.exit_code, result.boot_s
        if not junit.is_file():
            print(f"vcan: pytest wrote no report (exit {rc})")
            print(f"0 vcan tests passed on {CHANNEL} ({where})")
            return rc or 1
        return read_junit(junit), rc, boot


def _once_more(first: Tally, pytest_args: Sequence[str], native: bool, mem_mb: int, timeout_s: float,
               ci: bool) -> tuple[Tally, int]:
    """The failed tests once more in a fresh session (a fresh guest): a test passes there or fails.

    Why: the guest is one emulated CPU whose speed follows the host's load, and a run that misses its
    period is not the code's verdict. Each test already runs once more on the stops it can name as the
    guest's; this catches the others (a heartbeat late during an SDO burst, a period not kept). Both
    outcomes are printed, and a test failing twice fails the phase.
    """
    print(f"vcan: {len(first.failed)} test(s) failed; once more in a fresh "
          f"{'session' if native else 'guest'}: {', '.join(first.failed)}", flush=True)
    options = [a for a in pytest_args if a.startswith("-")]
    again = _session([*options, *first.failed], native, len(first.failed), mem_mb, timeout_s, ci)
    if isinstance(again, int):
        return first, again
    tally, rc, _ = again
    merged = Tally(passed=first.passed + tally.passed, failed=tally.failed, skipped=first.skipped + tally.skipped,
                   properties=first.properties + [(t, f"once more: {n}", v) for t, n, v in tally.properties])
    for n in tally.passed:
        print(f"vcan: passed once more: {n} (failed in the first session)")
    return merged, rc


def summarise(tally: Tally, expected: Sequence[str], rc: int, where: str, boot: float | None, ci: bool) -> int:
    """Print measurements, problems and the final line; the exit code honours CI rules."""
    for test, name, value in tally.properties:
        print(f"vcan measurement: {test}: {name} = {value}")
    if boot is not None:
        print(f"vcan measurement: boot-to-first-command = {boot:.2f} s")
    ran = set(tally.passed + tally.failed + tally.skipped)
    missing = [n for n in expected if n not in ran]
    for n in tally.failed:
        print(f"vcan: FAILED {n}")
    for n in tally.skipped:
        print(f"vcan: skipped {n}{' (CI: failure)' if ci else ''}")
    for n in missing:
        print(f"vcan: did not run {n}{' (CI: failure)' if ci else ''}")
    parts = [f"{len(tally.passed)} vcan tests passed"]
    if tally.failed:
        parts.append(f"{len(tally.failed)} failed")
    if tally.skipped:
        parts.append(f"{len(tally.skipped)} skipped")
    if missing:
        parts.append(f"{len(missing)} did not run")
    print(", ".join(parts) + f" on {CHANNEL} ({where})")
    if tally.failed or rc not in (0, 5):
        return rc or 1
    if ci and (tally.skipped or missing or not tally.passed):
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: `python tools/vcan/run.py [--uml] [--mem MB] [--timeout S] [PYTEST ARGS...]`."""
    parser = argparse.ArgumentParser(prog="tools/vcan/run.py", description=__doc__.splitlines()[0])
    parser.add_argument("--uml", action="store_true", help="use user-mode linux even if the host has vcan")
    parser.add_argument("--mem", type=int, default=1024, help="guest RAM, MiB (default 1024)")
    parser.add_argument("--timeout", type=float, default=1500.0,
                        help="wall-time limit of each guest session, s (default 1500: a loaded host took 900 s "
                             "for 7 tests)")
    args, pytest_args = parser.parse_known_args(argv)
    try:
        return run(pytest_args, args.uml, args.mem, args.timeout)
    except harness.HarnessError as exc:
        print(f"vcan: error: {exc}")
        return 1 if in_ci() else 3


if __name__ == "__main__":
    sys.exit(main())
