"""Where a recording goes: an .rrd file (written atomically), a spawned viewer, a gRPC URL.

The .rrd is written to `FILE.part` and renamed to `FILE` on close, so a crash never leaves a
half-written FILE behind. The CLI flags `--rrd/-o`, `--spawn`, `--connect` map onto `SinkSpec`.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from bridge.errors import UserError

DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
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
        """UserError (one line) if the .rrd's directory does not exist."""
        if self.rrd is not None and not self.rrd.parent.is_dir():
            raise UserError(f"--rrd {self.rrd}: directory {self.rrd.parent} does not exist")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SinkSpec:
        """From the flags `add_sink_arguments` added."""
        rrd = getattr(args, "rrd", None)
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
        self.flush_timeout_s = 3.0
        self.flush_error: str | None = None
        if not spec.enabled:
            return
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if spec.rrd is not None:
            part = spec.part_path
            assert part is not None
            spec.check_rrd_dir()
            sinks.append(rr.FileSink(part))
        if spec.spawn:
            rr.spawn(connect=False, hide_welcome_screen=True)
            sinks.append(rr.GrpcSink(DEFAULT_GRPC_URL))
        if spec.connect is not None and not (spec.spawn and spec.connect == DEFAULT_GRPC_URL):
            sinks.append(rr.GrpcSink(spec.connect))
        self.stream.set_sinks(*sinks, default_blueprint=blueprint)

    def close(self, finalise: bool = True) -> Path | None:
        """Flush, finalise the file (footer), rename FILE.part → FILE; returns FILE (or None).
        `finalise=False` (the run that fed it died) flushes but leaves FILE.part: it is not a whole run."""
        if self._closed:
            return self.spec.rrd if finalise else None
        self._closed = True
        if not self.spec.enabled:
            return None
        # A viewer that is gone must not hang the end of a run: bounded wait for network sinks.
        network = self.spec.spawn or self.spec.connect is not None
        try:
            self.stream.flush(timeout_sec=self.flush_timeout_s if network else 1e38)
        except Exception as exc:  # rerun raises on timeout; the file sink is finalised below anyway
            self.flush_error = f"telemetry flush to the viewer did not finish: {exc}"
        self.stream.disconnect()
        if not finalise:
            return None
        if self.spec.rrd is not None:
            part = self.spec.part_path
            assert part is not None
            os.replace(part, self.spec.rrd)
        return self.spec.rrd
