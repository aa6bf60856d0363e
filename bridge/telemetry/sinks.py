"""Where a recording goes: an .rrd file (written atomically), a spawned viewer, a gRPC URL.

The .rrd is written to `FILE.part` and renamed to `FILE` on close, only when Rerun's footer check
says the file is whole (`rrdfile`), so neither a crash nor a failed write (a full disk) ever leaves
a half-written FILE behind or replaces an earlier FILE with one. The CLI flags `--rrd/-o`,
`--spawn`, `--connect` map onto `SinkSpec`.
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from bridge.errors import UserError
from bridge.outfiles import check_creatable, claim_part

from .rrdfile import incomplete_reason

DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
#: bound on the wait for the file sink at close: finite, because Rerun 0.41's wait without a bound
#: never returns once its file writer has failed (a full disk); with one it reports the failure
FILE_FLUSH_TIMEOUT_S = 60.0
#: ... and a file that has not grown for this long while the flush is not done has a failed writer (a full
#: disk): Rerun 0.41 then waits out the whole bound, longer than the parent process waits for its child
FILE_STALL_S = 3.0
FLUSH_POLL_S = 0.25
STALL_RECHECK_S = 0.75   # ... and a file still at the size an earlier wait saw it stall at gets this long
NETWORK_FLUSH_TIMEOUT_S = 3.0   # a viewer that is gone must not hold up the end of a run
#: bound on `OpenRecording.settle`'s wait after each batch the writer sends (the child has its parent's
#: queue of cycles behind it: 100 s at a 10 ms cycle)
SETTLE_TIMEOUT_S = 5.0
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


@dataclass(frozen=True)
class SinkSpec:
    """Which sinks to attach; none at all means telemetry is disabled (logging is a no-op)."""

    rrd: Path | None = None
    spawn: bool = False
    connect: str | None = None

    def __post_init__(self) -> None:
        if self.connect is not None and not self.connect.startswith(_URL_SCHEMES):
            raise UserError(f"--connect {self.connect!r}: expected a URL starting with "
                             f"{', '.join(_URL_SCHEMES)} (e.g. {DEFAULT_GRPC_URL})")

    @property
    def enabled(self) -> bool:
        """True when at least one sink is asked for."""
        return self.rrd is not None or self.spawn or self.connect is not None

    @property
    def part_path(self) -> Path | None:
        """The temporary file the .rrd is written to until close."""
        return None if self.rrd is None else self.rrd.with_name(self.rrd.name + ".part")

    def check_rrd_dir(self) -> None:
        """UserError (one line, exit 2) unless the .rrd's directory exists and can take a new file."""
        if self.rrd is not None:
            check_creatable("--rrd", self.rrd)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SinkSpec:
        """From the flags `add_sink_arguments` added; `--rrd ''` is refused (one line, exit 2)."""
        rrd = getattr(args, "rrd", None)
        if rrd is not None and not rrd.strip():
            raise UserError("--rrd/-o '': expected a file name", 2)
        return cls(rrd=Path(rrd) if rrd else None, spawn=bool(getattr(args, "spawn", False)),
                   connect=getattr(args, "connect", None))


def add_sink_arguments(parser: argparse.ArgumentParser, *, short_o: bool = True) -> None:
    """Add `--rrd FILE` (and `-o`), `--spawn`, `--connect [URL]` to a sub-command's parser."""
    flags = ["--rrd", "-o"] if short_o else ["--rrd"]
    parser.add_argument(*flags, dest="rrd", metavar="FILE", help="write the Rerun recording to FILE (.rrd)")
    parser.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer and stream to it")
    parser.add_argument("--connect", nargs="?", const=DEFAULT_GRPC_URL, default=None, metavar="URL",
                        help=f"stream to a running viewer over gRPC (default {DEFAULT_GRPC_URL})")


class OpenRecording:
    """A RecordingStream attached to the sinks of a SinkSpec; `close()` finalises and renames."""

    def __init__(self, spec: SinkSpec, *, application_id: str, recording_id: str | None,
                 blueprint: rrb.BlueprintLike | None) -> None:
        self.spec = spec
        self.stream = rr.RecordingStream(application_id, recording_id=recording_id,
                                         default_enabled=spec.enabled, send_properties=spec.enabled)
        # Only our explicit timelines (cycle, time): replay and live then have identical indices.
        self.stream.set_log_tick_enabled(False)
        self.stream.set_log_time_enabled(False)
        self._closed = False
        network = spec.spawn or spec.connect is not None
        self._file_only = spec.rrd is not None and not network   # a file alone: its flush is watched for progress
        self.flush_timeout_s = NETWORK_FLUSH_TIMEOUT_S if network else FILE_FLUSH_TIMEOUT_S
        self.flush_error: str | None = None    # the flush did not finish (a viewer gone, a failed file write)
        self.error: str | None = None          # why FILE was not written (FILE.part kept)
        self._settle_failed = False            # a `settle` did not finish: it is not tried again
        self._stalled_at: int | None = None     # FILE.part's size when a wait last saw it stall
        self._lock_fd: int | None = None        # the claim on FILE.part (outfiles.claim_part), until close
        if not spec.enabled:
            return
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if spec.rrd is not None:
            sinks.append(self._file_sink())
        if spec.spawn:
            rr.spawn(connect=False, hide_welcome_screen=True)
            sinks.append(rr.GrpcSink(DEFAULT_GRPC_URL))
        if spec.connect is not None and not (spec.spawn and spec.connect == DEFAULT_GRPC_URL):
            sinks.append(rr.GrpcSink(spec.connect))
        try:
            self.stream.set_sinks(*sinks, default_blueprint=blueprint)
        except RuntimeError as exc:   # Rerun opens the file here: e.g. a read-only disk
            self._release()
            raise UserError(f"--rrd {spec.rrd}: cannot write the recording: {exc}") from None

    def _flush(self, timeout_s: float) -> str | None:
        """One bounded flush; None when everything sent is written, else why not."""
        try:
            self.stream.flush(timeout_sec=timeout_s)
        except Exception as exc:  # noqa: BLE001 - rerun raises on a timeout or a failed writer; the file is checked after
            return f"telemetry flush did not finish: {exc}"
        return None

    def _wait_written(self, bound_s: float) -> tuple[str | None, bool]:
        """Wait until everything sent is written, at most `bound_s`: (None, False) when it is, else (why not,
        whether the writer stalled). A file alone is watched: short waits while FILE.part grows; one that
        stops growing for FILE_STALL_S before the flush is done has stalled (a full disk, which Rerun only
        logs: a plain wait would last its whole bound)."""
        if not self._file_only:
            return self._flush(bound_s), False
        part = self.spec.part_path
        assert part is not None
        deadline = time.monotonic() + bound_s
        size, grown = -1, time.monotonic()
        if self._stalled_at is not None:   # an earlier wait saw it stall here: still there, sooner a verdict
            size, grown = self._stalled_at, grown - (FILE_STALL_S - STALL_RECHECK_S)
        while (why := self._flush(min(FLUSH_POLL_S, max(deadline - time.monotonic(), 0.0)))) is not None:
            now = time.monotonic()
            now_size = part.stat().st_size if part.exists() else 0
            if now_size != size:
                size, grown = now_size, now
            elif now - grown >= FILE_STALL_S:
                self._stalled_at = size
                return (f"the file stopped growing at {size} bytes for {FILE_STALL_S:g} s before the flush was "
                        f"done (a full disk or a failed write)"), True
            if now >= deadline:
                return why, False
        return None, False

    def settle(self, timeout_s: float = SETTLE_TIMEOUT_S) -> None:
        """Wait, bounded, until what was sent so far is written, so that a large batch is encoded and
        freed before the next one piles up behind it in Rerun's queues (a peak of memory that stays
        resident). Once a wait fails (a failed or stalled writer) it is not tried again: `close()` finds
        out and reports it, as it always did."""
        if self._settle_failed or self._closed or not self.spec.enabled:
            return
        if self._wait_written(timeout_s)[0] is not None:
            self._settle_failed = True

    def _file_sink(self) -> rr.FileSink:
        """The sink writing FILE.part (a stale FILE.part from an earlier run is removed first)."""
        part = self.spec.part_path
        assert part is not None and self.spec.rrd is not None
        self.spec.check_rrd_dir()
        self._lock_fd = claim_part(part, "the recording")   # Rerun opens it by name; the lock stays ours
        return rr.FileSink(part)

    def close(self, finalise: bool = True) -> Path | None:
        """Flush, finalise the file (footer), rename FILE.part → FILE if it is whole; returns FILE, or
        None with `error` saying why (FILE.part kept). `finalise=False` (the run that fed it did not
        end normally) flushes but leaves FILE.part: it is not a whole run. The claim on FILE.part is
        given up last, so no other run can take the name before it is renamed."""
        try:
            return self._close(finalise)
        finally:
            self._release()

    def _release(self) -> None:
        """Give up the claim on FILE.part (idempotent)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def _close(self, finalise: bool) -> Path | None:
        """close() without the claim: flush, footer, the whole-file check and the rename."""
        if self._closed:
            return self.spec.rrd if finalise and self.error is None else None
        self._closed = True
        if not self.spec.enabled:
            return None
        self.flush_error, stalled = self._wait_written(self.flush_timeout_s)
        if not stalled:   # a stalled file writer would hold disconnect (which writes the footer) unbounded
            self.stream.disconnect()
        if not finalise or self.spec.rrd is None:
            return None
        part = self.spec.part_path
        assert part is not None
        self.error = incomplete_reason(part, self.flush_error)
        if self.error is not None:
            return None
        os.replace(part, self.spec.rrd)
        return self.spec.rrd
