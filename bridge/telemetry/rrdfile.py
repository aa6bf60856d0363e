"""Is a written `.rrd` whole? Rerun's own footer check, before `FILE.part` may become FILE.

Rerun writes the RRD footer (the manifest of every chunk) last, when the stream is finished. A
file whose writing failed part-way (a full disk, a size limit, a killed writer) has none; this is
what `rerun rrd verify` reports as "Missing RRD footer". Rerun 0.41 exposes the same check to
Python as `rerun_bindings.check_for_rrd_footer`.
"""
from __future__ import annotations

from pathlib import Path

from rerun_bindings import check_for_rrd_footer

from bridge.outfiles import free_space


def incomplete_reason(part: Path, flush_error: str | None = None) -> str | None:
    """None when `part` is a finished recording; otherwise one line saying what is wrong and why."""
    try:
        whole = bool(check_for_rrd_footer(part))
    except (OSError, RuntimeError) as exc:   # e.g. the file is gone
        return f"{part}: cannot be read back: {exc}"
    if whole:
        return None
    why = [f"Rerun: {flush_error}"] if flush_error else []
    free = free_space(part.parent)
    if free:
        why.append(free)
    detail = f" ({'; '.join(why)})" if why else ""
    return f"{part}: the recording is incomplete, it has no RRD footer{detail}"
