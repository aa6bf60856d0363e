"""The vcan harness itself (runs on the host, not marked vcan): module folder, RAM dir, shim, job
script, one UML boot, junit bookkeeping and the CI rule that a skipped vcan test fails."""
from __future__ import annotations

import ctypes
import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools.vcan import harness, run

ROOT = Path(__file__).resolve().parent.parent
PTRACE_GETREGSET, PTRACE_SETREGSET = harness.PTRACE_GETREGSET, harness.PTRACE_SETREGSET


def _need_uml() -> None:
    """Skip (fail in CI) when this machine cannot boot User-Mode Linux."""
    if harness.find_uml() is None or not harness.UML_MODULES.is_dir():
        msg = "linux.uml or /usr/lib/uml/modules missing (Debian user-mode-linux)"
        if run.in_ci():
            pytest.fail(f"CI: {msg}", pytrace=False)
        pytest.skip(msg)


def _fake_modules(root: Path, version: str, modules: list[str]) -> Path:
    d = root / version
    d.mkdir(parents=True)
    (d / "modules.dep").write_text("".join(f"kernel/{m}.ko: \n" for m in modules))
    return d


def test_find_module_dir_picks_the_folder_with_vcan(tmp_path: Path) -> None:
    """The newest folder whose modules.dep lists vcan and can-raw wins; folders without them are passed over."""
    _fake_modules(tmp_path, "6.1.9", ["drivers/net/can/vcan", "net/can/can-raw"])
    _fake_modules(tmp_path, "6.1.10", ["drivers/net/can/vcan", "net/can/can-raw"])
    _fake_modules(tmp_path, "6.2.0", ["net/can/can-raw"])  # newest, but no vcan
    assert harness.find_module_dir(tmp_path) == tmp_path / "6.1.10"


def test_find_module_dir_errors_name_the_folder(tmp_path: Path) -> None:
    """No usable folder gives an error naming the root and what it holds."""
    _fake_modules(tmp_path, "6.1.1", ["net/can/can"])
    with pytest.raises(harness.HarnessError, match=r"no module folder with vcan.ko.*6\.1\.1"):
        harness.find_module_dir(tmp_path)
    with pytest.raises(harness.HarnessError, match="no UML module folder"):
        harness.find_module_dir(tmp_path / "absent")


def test_real_module_dir_has_vcan() -> None:
    """On this machine the found folder really holds vcan.ko (not hard-coded: found by modules.dep)."""
    _need_uml()
    d = harness.find_module_dir()
    assert list(d.rglob("vcan.ko")), d


def test_ram_dir_checks(tmp_path: Path) -> None:
    """A RAM dir too small or absent is refused with the reason; a fitting one is accepted."""
    assert harness.check_ram_dir(tmp_path, 16) is None
    assert "not a directory" in (harness.check_ram_dir(tmp_path / "nope", 16) or "")
    free_mb = shutil.disk_usage(tmp_path).free // (1024 * 1024)
    assert "MiB free" in (harness.check_ram_dir(tmp_path, free_mb + 1024) or "")
    with pytest.raises(harness.HarnessError, match="no directory for the guest RAM file"):
        harness.pick_ram_dir(free_mb + 1024, [tmp_path])


def test_job_script_sets_env_cwd_and_quotes(tmp_path: Path) -> None:
    """job.sh exports the environment, enters cwd and runs argv exactly, quoting included."""
    (tmp_path / "job.sh").write_text(harness._job_script(
        [sys.executable, "-c", "import os,sys; print(os.getcwd(), os.environ['X_Y'], sys.argv[1:])", "a b", "$HOME"],
        tmp_path, {"X_Y": "it's $x"}))
    out = subprocess.run(["sh", str(tmp_path / "job.sh")], capture_output=True, text=True,
                         env={"VCAN_JOBDIR": str(tmp_path), "PATH": os.environ["PATH"]}, check=True).stdout
    assert out.strip() == f"{tmp_path} it's $x ['a b', '$HOME']"
    assert float((tmp_path / "started").read_text()) > 0
    with pytest.raises(harness.HarnessError, match="bad variable name"):
        harness._job_script(["true"], tmp_path, {"A-B": "1"})


@pytest.fixture(scope="module")
def shim_so(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shim built into a fresh folder (and found again there by its source hash)."""
    if shutil.which("gcc") is None:
        pytest.skip("gcc missing")
    build = tmp_path_factory.mktemp("shim")
    so = harness.build_shim(build_dir=build)
    assert harness.build_shim(build_dir=build) == so
    return so


def _shim_ptrace(so: Path) -> harness.PtraceFn:
    fn = ctypes.CDLL(str(so), use_errno=True).ptrace
    fn.restype = ctypes.c_long
    fn.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
    return fn


def _regset(fn: harness.PtraceFn, request: int, pid: int, buf: ctypes.Array[ctypes.c_char]) -> tuple[int, int, int]:
    """(result, iov_len afterwards, errno) of GET/SETREGSET(NT_X86_XSTATE) with the whole of `buf`."""
    iov = harness.IoVec(ctypes.cast(buf, ctypes.c_void_p), len(buf))
    rc = fn(request, pid, harness.NT_X86_XSTATE, ctypes.byref(iov))
    return rc, iov.len, ctypes.get_errno()


@pytest.mark.parametrize(("host", "uml", "needed"), [
    (832, 2696, False),    # AVX2-only host (AMD EPYC): the kernel truncates UML's iov_len
    (2696, 2696, False),   # AVX-512 without AMX: sizes match
    (11008, 2696, True),   # AVX-512 + AMX host: UML's SETREGSET would get EFAULT
    (0, 2696, False),      # no XSAVE: no XSTATE regset at all
])
def test_needs_xstate_shim_only_when_the_host_regset_is_larger(host: int, uml: int, needed: bool) -> None:
    """The decision from sizes alone, both ways, with injected sizes."""
    assert harness.needs_xstate_shim(host, uml) is needed


def test_shim_pads_a_prefix_shorter_than_the_measured_host_regset(shim_so: Path) -> None:
    """Padding branch, on any AVX host: a 576-byte GET/SET (legacy area + xsave header) through the shim works
    and keeps the tracee's state; libc alone gets EFAULT on the SET."""
    host, short = harness.host_xstate_bytes(), 576
    if host <= short:
        pytest.skip(f"host XSTATE regset is {host} bytes: nothing beyond the legacy area to pad")
    shim, libc = _shim_ptrace(shim_so), harness.libc_ptrace()
    with harness.stopped_tracee() as pid:
        full = ctypes.create_string_buffer(harness.XSTATE_PROBE_BYTES)
        assert _regset(libc, PTRACE_GETREGSET, pid, full)[:2] == (0, host)  # the harness measured what libc sees
        prefix = ctypes.create_string_buffer(short)
        assert _regset(shim, PTRACE_GETREGSET, pid, prefix)[:2] == (0, short)
        assert prefix.raw == full.raw[:short]
        rc, _, err = _regset(libc, PTRACE_SETREGSET, pid, prefix)
        assert (rc, err) == (-1, errno.EFAULT)  # what UML saw without the shim
        rc, n, err = _regset(shim, PTRACE_SETREGSET, pid, prefix)
        assert (rc, n) == (0, short), os.strerror(err)
        after = ctypes.create_string_buffer(host)
        assert _regset(libc, PTRACE_GETREGSET, pid, after)[:2] == (0, host)
        assert after.raw == full.raw[:host]  # the part beyond the prefix came back from the shim's last GET


@pytest.mark.parametrize("extra", [0, 64, None], ids=["host", "host+64", "64KiB"])
def test_shim_passes_a_prefix_of_host_size_or_more_straight_through(shim_so: Path, extra: int | None) -> None:
    """Pass-through branch: GET and SET with a prefix >= the measured host size behave exactly as libc's,
    iov_len coming back as min(prefix, host)."""
    host = harness.host_xstate_bytes()
    size = harness.XSTATE_PROBE_BYTES if extra is None else host + extra
    shim, libc = _shim_ptrace(shim_so), harness.libc_ptrace()
    with harness.stopped_tracee() as pid:
        via_shim, via_libc = ctypes.create_string_buffer(size), ctypes.create_string_buffer(size)
        assert _regset(shim, PTRACE_GETREGSET, pid, via_shim)[:2] == (0, min(size, host))
        assert _regset(libc, PTRACE_GETREGSET, pid, via_libc)[:2] == (0, min(size, host))
        assert via_shim.raw == via_libc.raw
        assert _regset(shim, PTRACE_SETREGSET, pid, via_shim)[:2] == (0, min(size, host))
        assert _regset(libc, PTRACE_SETREGSET, pid, via_libc)[:2] == (0, min(size, host))


def _fake_kernel(path: Path, xstate_len: int | None) -> Path:
    """A stand-in for linux.uml: does one XSTATE GETREGSET of `xstate_len` bytes on a tracee (None: none)."""
    body = "print('fake kernel: no ptrace call')\n" if xstate_len is None else (
        "import ctypes\n"
        "from tools.vcan import harness\n"
        "fn = ctypes.CDLL(None, use_errno=True).ptrace  # resolves to the preloaded shim\n"
        "fn.restype, fn.argtypes = ctypes.c_long, [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]\n"
        f"buf = ctypes.create_string_buffer({xstate_len})\n"
        "iov = harness.IoVec(ctypes.cast(buf, ctypes.c_void_p), len(buf))\n"
        "with harness.stopped_tracee() as pid:\n"
        "    fn(harness.PTRACE_GETREGSET, pid, harness.NT_X86_XSTATE, ctypes.byref(iov))\n"
        "print('fake kernel: the shim did not stop me')\n")
    path.write_text(f"#!{sys.executable}\nimport sys\nsys.path.insert(0, {str(ROOT)!r})\n{body}raise SystemExit(1)\n")
    path.chmod(0o755)
    return path


def test_probe_measures_the_kernels_buffer_and_caches_it_per_binary(
        shim_so: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The shim's probe mode records the first XSTATE iov_len; the cache is keyed by the binary; no call:
    fallback + warning."""
    kernel = _fake_kernel(tmp_path / "linux.uml", 1234)
    build = shim_so.parent
    assert harness.probe_uml_xstate(kernel, build) == 1234
    assert harness.uml_xstate_bytes(kernel, build) == 1234
    cached = build / f"uml-xstate-{harness._kernel_key(kernel)}.txt"
    cached.write_text("999\n")
    assert harness.uml_xstate_bytes(kernel, build) == 999  # read back, not probed again
    _fake_kernel(kernel, 43210)  # another binary at the same path: another key
    assert harness.uml_xstate_bytes(kernel, build) == 43210
    capsys.readouterr()
    silent = _fake_kernel(tmp_path / "silent.uml", None)
    assert harness.uml_xstate_bytes(silent, build) == harness.UML_XSTATE_FALLBACK
    err = capsys.readouterr().err
    assert "saw no NT_X86_XSTATE regset call" in err and "fake kernel: no ptrace call" in err and "not measured" in err
    assert not (build / f"uml-xstate-{harness._kernel_key(silent)}.txt").exists()


def test_shim_decision_for_this_machine_matches_the_measured_sizes(shim_so: Path) -> None:
    """On this host: the measured sizes decide the preload, and a boot without the shim fails exactly when it
    is needed."""
    _need_uml()
    kernel = harness.find_uml()
    assert kernel is not None
    build = shim_so.parent
    host, uml = harness.host_xstate_bytes(), harness.probe_uml_xstate(kernel, build)
    assert uml >= 576  # legacy area + xsave header at least (newer UMLs ask with 2 MiB first)
    assert harness.uml_xstate_bytes(kernel, build) == uml
    preload = harness.xstate_preload(kernel, build_dir=build)
    assert preload == ({"LD_PRELOAD": str(shim_so)} if host > uml else {})
    if host > uml:
        with pytest.raises(harness.HarnessError, match="guest gave no exit code"):
            harness.run_in_uml(["true"], mem_mb=128, timeout_s=60, echo=False, shim=False)
    else:
        assert harness.run_in_uml(["true"], mem_mb=128, timeout_s=60, echo=False, shim=False).exit_code == 0


def test_uml_boot_runs_command_with_vcan0_and_returns_its_exit_code() -> None:
    """One real boot: vcan0 is up, root is read-only, the workspace is writable, exit code 7 comes back."""
    _need_uml()
    scratch = ROOT / ".vcan"
    scratch.mkdir(exist_ok=True)
    probe = scratch / f"probe-{os.getpid()}"
    probe.unlink(missing_ok=True)
    script = (f"test \"$(cat /sys/class/net/vcan0/type)\" = 280 || exit 4; "
              f"touch /etc/cdpr-vcan-probe 2>/dev/null && exit 3; "
              f"echo guest-$X_PROBE > {probe}; exit 7")
    result = harness.run_in_uml(["sh", "-c", script], env={"X_PROBE": "ok"}, mem_mb=256, timeout_s=60, echo=False)
    try:
        assert result.exit_code == 7, result.output
        assert probe.read_text().strip() == "guest-ok"
        assert result.boot_s is not None and 0 < result.boot_s < result.wall_s
    finally:
        probe.unlink(missing_ok=True)


def test_junit_keys_match_collected_node_ids(tmp_path: Path) -> None:
    """read_junit() names tests by the same node ids pytest collects (classes, params), outcomes sorted right."""
    (tmp_path / "test_fake.py").write_text(
        "import pytest\n"
        "def test_ok(record_property): record_property('rate', '12')\n"
        "def test_bad(): assert 1 == 2\n"
        "def test_skip(): pytest.skip('why')\n"
        "class TestK:\n"
        "    @pytest.mark.parametrize('v', [1, 2])\n"
        "    def test_p(self, v): pass\n")
    base = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c", os.devnull, "--rootdir",
            str(tmp_path)]
    collected = subprocess.run(base + ["--collect-only", "test_fake.py"], cwd=tmp_path, capture_output=True,
                               text=True).stdout
    ids = [line for line in collected.splitlines() if "::" in line]
    subprocess.run(base + ["--junitxml=j.xml", "-o", "junit_family=xunit1", "test_fake.py"], cwd=tmp_path,
                   capture_output=True)
    tally = run.read_junit(tmp_path / "j.xml")
    assert len(ids) == 5
    assert sorted(ids) == sorted(tally.passed + tally.failed + tally.skipped)
    assert tally.failed == ["test_fake.py::test_bad"]
    assert tally.skipped == ["test_fake.py::test_skip"]
    assert len(tally.passed) == 3
    assert ("test_ok", "rate", "12") in tally.properties


def test_summary_line_and_ci_rules(capsys: pytest.CaptureFixture[str]) -> None:
    """All passed: exit 0 and the summary line; skipped or missing tests fail only in CI."""
    ok = run.Tally(passed=["tests/test_a.py::test_x", "tests/test_a.py::test_y"])
    assert run.summarise(ok, ["tests/test_a.py::test_x", "tests/test_a.py::test_y"], 0, "user-mode linux", 1.5,
                         ci=True) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "2 vcan tests passed on vcan0 (user-mode linux)"
    partial = run.Tally(passed=["tests/test_a.py::test_x"], skipped=["tests/test_a.py::test_y"])
    expected = ["tests/test_a.py::test_x", "tests/test_a.py::test_y", "tests/test_a.py::test_z"]
    assert run.summarise(partial, expected, 0, "native", None, ci=False) == 0
    assert run.summarise(partial, expected, 0, "native", None, ci=True) == 1
    out = capsys.readouterr().out
    assert "did not run tests/test_a.py::test_z (CI: failure)" in out
    assert out.splitlines()[-1] == "1 vcan tests passed, 1 skipped, 1 did not run on vcan0 (native)"
    failed = run.Tally(passed=["tests/test_a.py::test_x"], failed=["tests/test_a.py::test_y"])
    assert run.summarise(failed, expected[:2], 1, "native", None, ci=False) == 1


def test_failed_tests_run_once_more_and_only_a_second_failure_fails(monkeypatch: pytest.MonkeyPatch,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """`_once_more` runs just the failed ids (with the options) in a fresh session; a test passing there
    passes, one failing twice fails the phase, and both outcomes are printed."""
    x, y, z = (f"tests/test_a.py::test_{c}" for c in "xyz")
    calls: list[list[str]] = []

    def session(args, native, count, mem_mb, timeout_s, ci):
        calls.append(list(args))
        return run.Tally(passed=[y], failed=[z], properties=[("test_y", "rate", "3")]), 1, None

    monkeypatch.setattr(run, "_session", session)
    first = run.Tally(passed=[x], failed=[y, z])
    tally, rc = run._once_more(first, ["-x", "tests/test_a.py"], True, 512, 60.0, ci=True)
    assert calls == [["-x", y, z]]
    assert (tally.passed, tally.failed, rc) == ([x, y], [z], 1)
    assert ("test_y", "once more: rate", "3") in tally.properties
    out = capsys.readouterr().out
    assert f"passed once more: {y} (failed in the first session)" in out
    assert f"once more in a fresh session: {y}, {z}" in out
    assert run.summarise(tally, [x, y, z], rc, "native", None, ci=True) == 1
    monkeypatch.setattr(run, "_session", lambda *a: (run.Tally(passed=[y, z]), 0, None))
    tally, rc = run._once_more(first, [], True, 512, 60.0, ci=True)
    assert run.summarise(tally, [x, y, z], rc, "native", None, ci=True) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "3 vcan tests passed on vcan0 (native)"


def test_conftest_turns_skipped_vcan_test_into_failure_in_ci(tmp_path: Path) -> None:
    """With CI=true a vcan test whose channel is absent fails; without CI it skips."""
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_needs_bus.py").write_text(
        "import pytest\n@pytest.mark.vcan\ndef test_bus(vcan_channel): assert vcan_channel\n"
        "@pytest.mark.vcan\ndef test_skips(): pytest.skip('no drives here')\n")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c", os.devnull, "--rootdir", str(tmp_path),
           "-W", "ignore::pytest.PytestUnknownMarkWarning", "test_needs_bus.py"]
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["CDPR_CAN_CHANNEL"] = "nosuchcan9"
    local = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert local.returncode == 0 and "2 skipped" in local.stdout, local.stdout
    ci = subprocess.run(cmd, cwd=tmp_path, env=dict(env, CI="true"), capture_output=True, text=True)
    assert ci.returncode == 1, ci.stdout
    assert "1 failed, 1 error" in ci.stdout and "nosuchcan9" in ci.stdout, ci.stdout  # fixture fails in setup
    assert "vcan test skipped, counted as failure: no drives here" in ci.stdout, ci.stdout  # the hook


def test_guest_that_never_reports_is_a_harness_error(tmp_path: Path) -> None:
    """A kernel that dies without writing rc gives a HarnessError carrying its last console line."""
    _need_uml()  # the module folder must exist; the kernel itself is a stand-in
    fake = tmp_path / "linux.uml"
    fake.write_text("#!/bin/sh\necho 'SELinux: noise'\necho 'Kernel panic - not syncing: fake'\nexit 1\n")
    fake.chmod(0o755)
    with pytest.raises(harness.HarnessError, match="guest gave no exit code.*Kernel panic - not syncing: fake"):
        harness.run_in_uml(["true"], uml=str(fake), mem_mb=64, timeout_s=10, echo=False, shim=False)
