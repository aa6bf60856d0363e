"""Run a command on a real SocketCAN vcan0 inside User-Mode Linux (docs/vcan.md).

Measures the host's and UML's XSTATE regset sizes and builds and preloads the ptrace shim where
UML's buffer is the smaller, finds the UML kernel's module folder, picks a RAM-file directory,
boots `linux.uml` with the host filesystem as a read-only root and the workspace writable, runs
one command and returns its exit code.  Also answers whether the host kernel has vcan natively.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import errno
import functools
import hashlib
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
VCAN_DIR = Path(__file__).resolve().parent
SHIM_SOURCE = VCAN_DIR / "shim" / "uml_xstate_shim.c"
BUILD_DIR = VCAN_DIR / "build"
INIT_SCRIPT = VCAN_DIR / "init.sh"
UML_MODULES = Path("/usr/lib/uml/modules")
UML_CANDIDATES = ("linux.uml", "linux", "vmlinux")
GUEST_NICE = -10   # host scheduling of the guest (see _niced)
PTRACE_TRACEME, PTRACE_GETREGSET, PTRACE_SETREGSET, NT_X86_XSTATE = 0, 0x4204, 0x4205, 0x202
XSTATE_PROBE_BYTES = 64 * 1024  # larger than any x86 XSAVE area to date
SHIM_PROBE_ENV = "UML_XSTATE_SHIM_PROBE"  # shim probe mode: record UML's first XSTATE iov_len, exit
PROBE_MEM_MB = 32
# Only used when UML's buffer could not be measured (a warning says so): Debian's UML 6.1 passes 2,696 bytes.
UML_XSTATE_FALLBACK = 2696
# Kernel lines printed on every boot of Debian's UML that say nothing about our job.
BOOT_NOISE = (
    "SELinux:",
    "mmapper_init",
    "Failed to initialize ubd device",
    "sysrq: Power Off",
    "reboot: Power down",
    "Warning: tempdir",
    "mount: /dev: devtmpfs already mounted",
    "dmesg(1) may have more information",
)


class HarnessError(RuntimeError):
    """The guest could not be built, booted or did not report back: one line saying why."""


@dataclass
class GuestResult:
    """What one guest run produced: the job's exit code, timings and console output."""

    exit_code: int
    boot_s: float | None  # host launch -> guest job start (first command), seconds
    wall_s: float  # host launch -> UML exit, seconds
    output: list[str] = field(default_factory=list)


def find_uml(path: str | None = None) -> Path | None:
    """The UML kernel binary: `path`, $CDPR_UML, or linux.uml on PATH / /usr/bin; None if absent."""
    for candidate in (path, os.environ.get("CDPR_UML")):
        if candidate:
            p = Path(candidate)
            return p if p.is_file() and os.access(p, os.X_OK) else None
    found = shutil.which("linux.uml")
    if found:
        return Path(found)
    p = Path("/usr/bin/linux.uml")
    return p if p.is_file() else None


def find_module_dir(root: Path = UML_MODULES) -> Path:
    """The UML kernel's module folder under `root` that ships vcan and can-raw (newest first)."""
    if not root.is_dir():
        raise HarnessError(f"{root}: no UML module folder (install Debian's user-mode-linux)")
    candidates = sorted((d for d in root.iterdir() if d.is_dir()), key=lambda d: _version_key(d.name), reverse=True)
    for d in candidates:
        dep = d / "modules.dep"
        if not dep.is_file():
            continue
        text = dep.read_text(errors="replace")
        if "/vcan.ko" in text and "/can-raw.ko" in text:
            return d
    names = ", ".join(d.name for d in candidates) or "none"
    raise HarnessError(f"{root}: no module folder with vcan.ko and can-raw.ko in modules.dep (folders: {names})")


def _version_key(name: str) -> tuple[int, ...]:
    """Sort key for kernel release names like 6.1.176 (non-numeric parts sort low)."""
    parts = []
    for piece in name.replace("-", ".").split("."):
        parts.append(int(piece) if piece.isdigit() else -1)
    return tuple(parts)


def build_shim(source: Path = SHIM_SOURCE, build_dir: Path = BUILD_DIR, cc: str | None = None) -> Path:
    """Compile the LD_PRELOAD ptrace shim (cached by source hash) and return the .so path."""
    if not source.is_file():
        raise HarnessError(f"{source}: shim source missing")
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:12]
    out = build_dir / f"uml_xstate_shim-{digest}.so"
    if out.is_file():
        return out
    compiler = cc or os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not compiler:
        raise HarnessError("no C compiler (gcc) to build the UML ptrace shim: install gcc")
    build_dir.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".so.{os.getpid()}.tmp")
    cmd = [compiler, "-O2", "-Wall", "-Wextra", "-fPIC", "-shared", "-o", str(tmp), str(source), "-ldl", "-lpthread"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        first = (proc.stderr.strip().splitlines() or ["(no output)"])[0]
        raise HarnessError(f"{source}: shim build failed ({compiler} exit {proc.returncode}): {first}")
    tmp.replace(out)
    return out


class IoVec(ctypes.Structure):
    """struct iovec, as PTRACE_GETREGSET/SETREGSET take it."""

    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


PtraceFn = Callable[[int, int, int | None, object], int]


def libc_ptrace() -> PtraceFn:
    """glibc's own ptrace() (looked up in libc.so.6, so never a preloaded wrapper), errno kept."""
    fn = ctypes.CDLL("libc.so.6", use_errno=True).ptrace
    fn.restype = ctypes.c_long
    fn.argtypes = [ctypes.c_long, ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p]
    return fn


@contextlib.contextmanager
def stopped_tracee() -> Iterator[int]:
    """A forked child that did PTRACE_TRACEME and stopped itself (SIGSTOP); killed on exit."""
    ptrace = libc_ptrace()
    pid = os.fork()
    if pid == 0:  # child: be traced, stop, wait to be killed
        if ptrace(PTRACE_TRACEME, 0, None, None) == 0:
            os.kill(os.getpid(), signal.SIGSTOP)
        os._exit(1)
    try:
        _, status = os.waitpid(pid, 0)
        if not os.WIFSTOPPED(status):
            raise HarnessError("PTRACE_TRACEME failed in a child: ptrace is not permitted here (UML needs it)")
        yield pid
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, 0)


@functools.cache
def host_xstate_bytes() -> int:
    """The host kernel's NT_X86_XSTATE regset size: iov_len of a 64 KiB GETREGSET on a stopped child.

    0 on a CPU without XSAVE (no such regset; UML then uses the plain FP registers).  Cached per process.
    """
    ptrace = libc_ptrace()
    buf = ctypes.create_string_buffer(XSTATE_PROBE_BYTES)
    iov = IoVec(ctypes.cast(buf, ctypes.c_void_p), XSTATE_PROBE_BYTES)
    with stopped_tracee() as pid:
        if ptrace(PTRACE_GETREGSET, pid, NT_X86_XSTATE, ctypes.byref(iov)) == 0:
            return int(iov.len)
        err = ctypes.get_errno()
    if err == errno.ENODEV:
        return 0
    raise HarnessError(f"PTRACE_GETREGSET(NT_X86_XSTATE) on a stopped child failed: {os.strerror(err)}")


def needs_xstate_shim(host_bytes: int, uml_bytes: int) -> bool:
    """True when the host's XSTATE regset is larger than UML's buffer (UML's SETREGSET would get EFAULT).

    Where it is smaller or equal the kernel truncates UML's iov_len to its own size and all works.
    """
    return host_bytes > uml_bytes


def _kernel_key(kernel: Path) -> str:
    """Cache key of a UML binary on this host: real path, size, mtime and the host's XSTATE size
    (newer UML kernels size their buffer from the host CPU, so the binary alone does not fix it)."""
    real = kernel.resolve()
    st = real.stat()
    text = f"{real}|{st.st_size}|{st.st_mtime_ns}|host={host_xstate_bytes()}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def uml_xstate_bytes(kernel: Path, build_dir: Path = BUILD_DIR) -> int:
    """Bytes of the XSTATE buffer `kernel` passes to ptrace: probed once, cached in `build_dir`.

    If the probe measures nothing, warns on stderr and returns UML_XSTATE_FALLBACK (not cached).
    """
    cache = build_dir / f"uml-xstate-{_kernel_key(kernel)}.txt"
    with contextlib.suppress(OSError, ValueError):
        return int(cache.read_text())
    try:
        measured = probe_uml_xstate(kernel, build_dir)
    except HarnessError as exc:
        print(f"vcan harness: warning: {exc}; assuming UML's XSTATE buffer is {UML_XSTATE_FALLBACK} bytes "
              "(Debian UML 6.1), not measured", file=sys.stderr)
        return UML_XSTATE_FALLBACK
    build_dir.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(f"{measured}\n")
    tmp.replace(cache)
    return measured


def probe_uml_xstate(kernel: Path, build_dir: Path = BUILD_DIR, timeout_s: float = 30.0) -> int:
    """Start `kernel` with the shim in probe mode: the iov_len of its first XSTATE GET/SETREGSET.

    UML makes that call in its start-up checks; the shim records it and ends UML there (no boot).
    """
    so = build_shim(build_dir=build_dir)
    tmp = Path(tempfile.mkdtemp(prefix="cdpr-xstate-", dir=pick_ram_dir(PROBE_MEM_MB)))
    try:
        if " " in str(tmp):
            raise HarnessError(f"{tmp}: probe directory may not contain spaces (kernel command line)")
        record = tmp / "xstate"
        env = dict(os.environ, TMPDIR=str(tmp), LD_PRELOAD=str(so), **{SHIM_PROBE_ENV: str(record)})
        argv = [str(kernel), f"mem={PROBE_MEM_MB}M", f"uml_dir={tmp}", "con=null", "con0=null,fd:1",
                "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "ro", "quiet", "init=/bin/true"]
        how = _run_probe(argv, env, timeout_s)
        try:
            return int(record.read_text())
        except (OSError, ValueError):
            raise HarnessError(f"{kernel}: the probe saw no NT_X86_XSTATE regset call ({how})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _run_probe(argv: list[str], env: Mapping[str, str], timeout_s: float) -> str:
    """Run a probe in its own session, kill the session afterwards; how it ended, with its last line."""
    with subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          env=dict(env), start_new_session=True) as proc:
        try:
            out, _ = proc.communicate(timeout=timeout_s)
            how = f"exit {proc.returncode}"
        except subprocess.TimeoutExpired:
            out, how = b"", f"timed out after {timeout_s:.0f} s"
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
    lines = out.decode(errors="replace").strip().splitlines()
    return f"{how}: {lines[-1] if lines else 'no output'}"


def xstate_preload(kernel: Path, echo: bool = False, build_dir: Path = BUILD_DIR) -> dict[str, str]:
    """{"LD_PRELOAD": shim} when `kernel` needs the ptrace shim on this host (host XSTATE > UML's), else {}."""
    host, uml = host_xstate_bytes(), uml_xstate_bytes(kernel, build_dir)
    needed = needs_xstate_shim(host, uml)
    if echo:
        verdict = "preloading the ptrace shim" if needed else "no ptrace shim needed"
        print(f"vcan harness: XSTATE regset host {host} B, UML {uml} B: {verdict}", flush=True)
    return {"LD_PRELOAD": str(build_shim(build_dir=build_dir))} if needed else {}


def _mount_options(path: Path) -> tuple[str, set[str]]:
    """(mount point, options) of the filesystem holding `path`, from /proc/self/mountinfo."""
    best = "/"
    opts: set[str] = set()
    real = str(path.resolve())
    try:
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
    except OSError:
        return best, opts
    for line in lines:
        fields = line.split()
        if len(fields) < 6:
            continue
        mnt = fields[4].replace("\\040", " ")
        if (real == mnt or real.startswith(mnt.rstrip("/") + "/")) and len(mnt) >= len(best):
            best, opts = mnt, set(fields[5].split(","))
    return best, opts


def check_ram_dir(path: Path, mem_mb: int) -> str | None:
    """Why `path` cannot hold the guest's RAM file (None if it can): missing, too small, noexec."""
    if not path.is_dir():
        return f"{path}: not a directory"
    if not os.access(path, os.W_OK):
        return f"{path}: not writable"
    st = os.statvfs(path)
    free_mb = st.f_bavail * st.f_frsize // (1024 * 1024)
    need = mem_mb + 64
    if free_mb < need:
        return f"{path}: {free_mb} MiB free, guest RAM needs {need} MiB"
    mnt, opts = _mount_options(path)
    if "noexec" in opts:
        return f"{path}: mounted noexec (at {mnt}); UML maps its RAM file executable"
    return None


def pick_ram_dir(mem_mb: int, candidates: Iterable[str | os.PathLike[str]] | None = None) -> Path:
    """First directory able to hold the RAM file: $TMPDIR, /tmp, /var/tmp, then the workspace."""
    if candidates is None:
        candidates = [c for c in (os.environ.get("TMPDIR"), "/tmp", "/var/tmp", str(ROOT / ".vcan")) if c]
    reasons = []
    for c in candidates:
        p = Path(c)
        if p == ROOT / ".vcan":
            p.mkdir(exist_ok=True)
        why = check_ram_dir(p, mem_mb)
        if why is None:
            return p
        reasons.append(why)
    raise HarnessError("no directory for the guest RAM file: " + "; ".join(reasons))


def native_vcan(channel: str = "vcan0", create: bool = True) -> bool:
    """True if the host kernel has `channel` up as a CAN device, creating it if allowed and able."""
    if is_can_up(channel):
        return True
    if not create or os.geteuid() != 0:
        return False
    modprobe, ip = shutil.which("modprobe"), shutil.which("ip")
    if not (modprobe and ip):
        return False
    quiet: dict[str, Any] = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    if subprocess.call([modprobe, "-q", "vcan"], **quiet) != 0:
        return False
    if not Path(f"/sys/class/net/{channel}").exists():
        if subprocess.call([ip, "link", "add", "dev", channel, "type", "vcan"], **quiet) != 0:
            return False
    subprocess.call([ip, "link", "set", "up", channel], **quiet)
    return is_can_up(channel)


def is_can_up(channel: str) -> bool:
    """`channel` exists, is a CAN device (ARPHRD_CAN = 280) and is up."""
    base = Path("/sys/class/net") / channel
    try:
        kind = (base / "type").read_text().strip()
        flags = int((base / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return kind == "280" and bool(flags & 0x1)


def _job_script(command: Sequence[str], cwd: Path, env: Mapping[str, str]) -> str:
    """The guest's job.sh: environment, working directory, the command, a timestamp first."""
    lines = ["# written by tools/vcan/harness.py", 'date +%s.%N > "$VCAN_JOBDIR/started"']
    for key, value in env.items():
        if not key.replace("_", "a").isalnum() or key[0].isdigit():
            raise HarnessError(f"guest environment: bad variable name {key!r}")
        lines.append(f"export {key}={shlex.quote(value)}")
    lines.append(f"cd {shlex.quote(str(cwd))} || exit 99")
    lines.append(" ".join(shlex.quote(c) for c in command))
    return "\n".join(lines) + "\n"


def run_in_uml(
    command: Sequence[str],
    *,
    cwd: Path = ROOT,
    env: Mapping[str, str] | None = None,
    rw_dirs: Sequence[Path] = (ROOT,),
    mem_mb: int = 1024,
    timeout_s: float = 240.0,
    uml: str | None = None,
    echo: bool = True,
    shim: bool = True,
) -> GuestResult:
    """Boot UML once, run `command` (argv) with vcan0 up, return its exit code and timings.

    With `shim` the ptrace shim is preloaded where this host needs it (see xstate_preload).
    `rw_dirs` are mounted writable at the same path (the venv and project must live in one of
    them or be readable); everything else is the host's filesystem, read-only.
    """
    if not command:
        raise HarnessError("run_in_uml: empty command")
    kernel = find_uml(uml)
    if kernel is None:
        raise HarnessError("linux.uml not found: install Debian's user-mode-linux (or set CDPR_UML)")
    moddir = find_module_dir()
    ram_dir = pick_ram_dir(mem_mb)
    for d in rw_dirs:
        if not Path(d).is_dir():
            raise HarnessError(f"{d}: writable guest directory does not exist")
        if ":" in str(d) or " " in str(d):
            raise HarnessError(f"{d}: guest directories may not contain ':' or spaces (kernel command line)")
    jobdir = Path(tempfile.mkdtemp(prefix="cdpr-vcan-", dir=ram_dir))
    if " " in str(jobdir):
        raise HarnessError(f"{jobdir}: job directory may not contain spaces (kernel command line)")
    try:
        (jobdir / "job.sh").write_text(_job_script(command, cwd, dict(env or {})))
        host_env = dict(os.environ, TMPDIR=str(ram_dir))
        host_env.pop(SHIM_PROBE_ENV, None)  # probe mode would stop UML at its first XSTATE call
        if shim:
            host_env.update(xstate_preload(kernel, echo))
        argv = [
            "timeout", "-k", "5", str(int(timeout_s)), str(kernel),
            f"mem={mem_mb}M", "root=/dev/root", "rootfstype=hostfs", "rootflags=/", "ro", "quiet",
            "con=null", "con0=null,fd:1", f"uml_dir={jobdir}", f"init={INIT_SCRIPT}",
            f"VCAN_JOBDIR={jobdir}", f"VCAN_MODDIR={moddir}",
            "VCAN_RW=" + ":".join(str(Path(d)) for d in rw_dirs),
        ]
        t0 = time.time()
        output = _stream(argv, host_env, echo)
        wall = time.time() - t0
        rc_file = jobdir / "rc"
        if not rc_file.is_file():
            tail = " | ".join(output[-3:]) or "(no console output)"
            raise HarnessError(f"guest gave no exit code after {wall:.1f} s "
                               f"(boot failed or timed out after {timeout_s:.0f} s): {tail}")
        exit_code = int(rc_file.read_text().strip() or "255")
        boot = None
        started = jobdir / "started"
        if started.is_file():
            try:
                boot = float(started.read_text().strip()) - t0
            except ValueError:
                boot = None
        return GuestResult(exit_code=exit_code, boot_s=boot, wall_s=wall, output=output)
    finally:
        shutil.rmtree(jobdir, ignore_errors=True)


def _niced(argv: list[str]) -> list[str]:
    """`argv` under `nice -n GUEST_NICE` where raising the priority is permitted (root), else as it is. The
    guest runs a 16-drive bus and a master at a 20 ms SYNC on one host CPU; at host load 2 without this its
    cycles took 40-60 ms (measured) and the real-time tests failed on the host's load, not the code."""
    nice = shutil.which("nice")
    return [nice, "-n", str(GUEST_NICE), *argv] if nice and os.geteuid() == 0 else argv


def _stream(argv: list[str], env: Mapping[str, str], echo: bool) -> list[str]:
    """Run UML, echo its console (minus boot noise) line by line, return the kept lines."""
    kept: list[str] = []
    with subprocess.Popen(_niced(argv), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          env=dict(env), start_new_session=True) as proc:
        assert proc.stdout is not None
        try:
            for raw in proc.stdout:
                line = raw.decode(errors="replace").rstrip("\r\n").replace("\r", "")
                if any(line.startswith(n) for n in BOOT_NOISE) or line.strip().startswith("dmesg(1)"):
                    continue
                kept.append(line)
                if echo:
                    print(line, flush=True)
            proc.wait()
        except BaseException:  # Ctrl-C or an error here: take the guest down, it is in its own session
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            raise
    return kept


def main(argv: Sequence[str] | None = None) -> int:
    """By hand: `python -m tools.vcan.harness [--mem MB] [--timeout S] -- CMD ...` runs CMD in UML."""
    parser = argparse.ArgumentParser(prog="tools.vcan.harness", description=main.__doc__)
    parser.add_argument("--mem", type=int, default=1024, help="guest RAM, MiB (default 1024)")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds before the guest is killed")
    parser.add_argument("command", nargs="+", help="command and arguments to run inside the guest")
    args = parser.parse_args(argv)
    try:
        result = run_in_uml(args.command, mem_mb=args.mem, timeout_s=args.timeout,
                            env={"CDPR_CAN_INTERFACE": "socketcan", "CDPR_CAN_CHANNEL": "vcan0"})
    except HarnessError as exc:
        print(f"vcan harness: error: {exc}", file=sys.stderr)
        return 2
    boot = f"{result.boot_s:.2f} s" if result.boot_s is not None else "unknown"
    print(f"vcan harness: exit {result.exit_code}, boot-to-first-command {boot}, wall {result.wall_s:.2f} s",
          file=sys.stderr)
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
