"""A copy of a robot YAML with identified drive models written in: `carriages.overrides.N` (the four
drive-model keys) and the top-level `identification` section, under a comment header saying what was
identified when; or with the identities a scan read (`drives.nodes.N` serial and revision numbers,
`node_table_text`).

The rest of the file stays as it was: the edit is made on the text (comments kept) and accepted only
when the result reads back as exactly the data wanted; otherwise the data is dumped whole
(`yaml.safe_dump`, comments lost). Relative paths under `PATH_KEYS` are rewritten so that they still
name the same file from the copy's folder. Files are written as FILE.part and renamed onto FILE.
"""
from __future__ import annotations

import copy
import json
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from bridge.errors import UserError
from bridge.outfiles import part_of, remove_stale
from drivers.drive_model import DriveModel

HEADER_MARK = "# cdpr commission identify"   # first line of the header; the header ends at a blank line
#: dotted keys whose values are file paths relative to the YAML's folder (a string, or strings inside a
#: mapping or list there; `*` is every key of a mapping): add a key here when the YAML gets one
PATH_KEYS: tuple[str, ...] = ("eds", "drives.eds", "drives.nodes.*.eds")
MODEL_KEYS = ("lag_s", "delay_periods", "interpolation", "velocity_feed_forward")
WIDTH = 100                                   # flow mappings are wrapped to this many characters
_PLAIN = re.compile(r"^[A-Za-z_][A-Za-z0-9_./+-]*$")


def model_entry(m: DriveModel) -> dict[str, Any]:
    """A DriveModel as the four `carriages.overrides.N` keys (τ to 0.1 µs)."""
    return {"lag_s": round(float(m.lag_s), 7), "delay_periods": int(m.delay_periods),
            "interpolation": m.interpolation, "velocity_feed_forward": bool(m.velocity_feed_forward)}


def yaml_number(x: float) -> str:
    """A float exactly (shortest repr) as YAML 1.1 reads back as a float: always a dot before an
    exponent (1.0e-05, not 1e-05, which YAML 1.1 reads as text)."""
    v = float(x)
    if v != v:
        return ".nan"
    if v in (float("inf"), float("-inf")):
        return ".inf" if v > 0 else "-.inf"
    mant, e, exp = repr(v).partition("e")
    if "." not in mant:
        mant += ".0"
    return mant + (e + exp if e else "")


def flow(value: Any) -> str:
    """One value in YAML flow style (mappings, lists, numbers, booleans, text)."""
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{flow(k)}: {flow(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(flow(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return yaml_number(value)
    if value is None:
        return "null"
    text = str(value)
    if _PLAIN.match(text) and yaml.safe_load(text) == text:
        return text
    return json.dumps(text)   # a double-quoted YAML scalar


def _wrapped(key: str, items: list[str], indent: int) -> list[str]:
    """`key: {a, b, …}` wrapped at WIDTH, continuation lines indented 4 more than the key."""
    lines, cur = [], " " * indent + f"{key}: {{"
    for i, it in enumerate(items):
        piece = it + (", " if i < len(items) - 1 else "}")
        if len(cur) + len(piece) > WIDTH and not cur.endswith("{"):
            lines.append(cur.rstrip())
            cur = " " * (indent + 4)
        cur += piece
    if not items:
        cur += "}"
    lines.append(cur)
    return lines


def section_lines(section: Mapping[str, Any], formats: Mapping[str, Callable[[Any], str]]) -> list[str]:
    """The `identification` section as block YAML lines (per-node maps as wrapped flow mappings)."""
    out = ["identification:                     # measured by `cdpr commission identify` (docs/commissioning.md)"]
    for key, value in section.items():
        fmt = formats.get(key, flow)
        if isinstance(value, Mapping):
            out += _wrapped(key, [f"{k}: {fmt(v)}" for k, v in value.items()], 2)
        else:
            out.append(f"  {key}: {fmt(value)}")
    return out


# --------------------------------------------------------------------------- the data wanted

def rebase_paths(data: dict, rebase: Callable[[str], str]) -> dict:
    """`data` with every string under PATH_KEYS passed through `rebase` (in place; returned)."""
    def fix(v: Any) -> Any:
        if isinstance(v, str):
            return rebase(v)
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v
    for dotted in PATH_KEYS:
        *head, last = dotted.split(".")
        level: list[Any] = [data]
        for k in head:
            level = [c[x] for c in level if isinstance(c, dict) for x in (c if k == "*" else [k]) if x in c]
        for cur in level:
            if isinstance(cur, dict) and last in cur:
                cur[last] = fix(cur[last])
    return data


def rebaser(src: Path, dst: Path) -> Callable[[str], str]:
    """Relative path in the YAML at `src` → the same file, relative to the YAML at `dst` (absolute and
    `~` paths unchanged)."""
    a, b = src.resolve().parent, dst.resolve().parent

    def rebase(value: str) -> str:
        if a == b or os.path.isabs(value) or value.startswith("~") or not value.strip():
            return value
        return Path(os.path.relpath(a / value, b)).as_posix()
    return rebase


def wanted_data(data: dict, overrides: Mapping[int, Mapping[str, Any]], section: Mapping[str, Any],
                rebase: Callable[[str], str]) -> dict:
    """The source document with the identified override keys merged in, the section set, paths rebased."""
    out = copy.deepcopy(data)
    car = out.setdefault("carriages", {})
    ov = car.get("overrides") or {}
    merged = {int(k) if isinstance(k, str) and k.strip().isdigit() else k: dict(v or {}) for k, v in ov.items()}
    for node, entry in overrides.items():
        merged.setdefault(node, {}).update(entry)
    car["overrides"] = dict(sorted(merged.items(), key=lambda kv: (not isinstance(kv[0], int), kv[0])))
    out["identification"] = dict(section)
    return rebase_paths(out, rebase)


# --------------------------------------------------------------------------- the text edit

def strip_header(text: str) -> str:
    """The text without an earlier identify header (HEADER_MARK up to the first blank line)."""
    if not text.startswith(HEADER_MARK):
        return text
    cut = text.find("\n\n")
    return "" if cut < 0 else text[cut + 2:]


def _content_end(node: yaml.Node) -> int:
    """Where a node's own text ends (a block collection: its last value's end, not the comments after)."""
    if isinstance(node, (yaml.MappingNode, yaml.SequenceNode)) and not node.flow_style and node.value:
        last = node.value[-1]
        return _content_end(last[1] if isinstance(node, yaml.MappingNode) else last)
    return node.end_mark.index


def _find(node: yaml.Node, key: str) -> tuple[yaml.Node, yaml.Node] | None:
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode) and k.value == key:
                return k, v
    return None


def _line_end(text: str, i: int) -> int:
    j = text.find("\n", i)
    return len(text) if j < 0 else j


def _edits(text: str, root: yaml.MappingNode, override_lines: list[str], section: list[str],
           data: dict, rebase: Callable[[str], str]) -> list[tuple[int, int, str]]:
    """(start, end, replacement) spans of the original text, not overlapping."""
    edits: list[tuple[int, int, str]] = []
    car = _find(root, "carriages")
    if car is None or not isinstance(car[1], yaml.MappingNode) or car[1].flow_style:
        raise ValueError("carriages is not a block mapping")
    cnode = car[1]
    ov = _find(cnode, "overrides")
    if ov is None:
        col = cnode.value[0][0].start_mark.column
        block = "\n".join([" " * col + "overrides:"] + [" " * (col + 2) + ln for ln in override_lines])
        end = _content_end(cnode)
        edits.append((end, end, "\n" + block))
    else:
        key, val = ov
        col = key.start_mark.column + 2
        if isinstance(val, yaml.MappingNode) and not val.flow_style:
            col = val.start_mark.column
            body = ("\n" + " " * col).join(override_lines)
            edits.append((val.start_mark.index, _content_end(val), body))
        else:   # {} or a flow mapping or nothing after `overrides:`: the block goes on the lines after
            if val.start_mark.line != key.start_mark.line:
                raise ValueError("carriages.overrides: a flow value on its own line")
            at = _line_end(text, val.end_mark.index)
            rest = text[val.end_mark.index:at].strip()   # a comment after the value keeps its column
            edits.append((val.start_mark.index, val.end_mark.index,
                          " " * (val.end_mark.index - val.start_mark.index) if rest else ""))
            edits.append((at, at, "".join("\n" + " " * col + ln for ln in override_lines)))
    ident = _find(root, "identification")
    if ident is None:
        end = len(text)
        edits.append((end, end, ("" if text.endswith("\n") else "\n") + "\n" + "\n".join(section) + "\n"))
    else:
        edits.append((ident[0].start_mark.index, _content_end(ident[1]), "\n".join(section)))
    for node in _path_key_nodes(root):
        edits += _path_edits(node, rebase)
    return edits


def _path_key_nodes(root: yaml.Node) -> list[yaml.Node]:
    """The value nodes of every PATH_KEYS key in the document (`*` matches any key at its level)."""
    out: list[yaml.Node] = []
    for dotted in PATH_KEYS:
        level: list[yaml.Node] = [root]
        for k in dotted.split("."):
            level = [v for n in level if isinstance(n, yaml.MappingNode)
                     for kn, v in n.value if isinstance(kn, yaml.ScalarNode) and (k == "*" or kn.value == k)]
        out += level
    return out


def _path_edits(node: yaml.Node, rebase: Callable[[str], str]) -> list[tuple[int, int, str]]:
    """Replacements of every path string in `node` by its rebased form (double-quoted)."""
    if isinstance(node, yaml.ScalarNode):
        new = rebase(node.value)
        return [] if new == node.value else [(node.start_mark.index, node.end_mark.index, json.dumps(new))]
    kids = [v for _, v in node.value] if isinstance(node, yaml.MappingNode) else list(node.value)
    return [e for k in kids for e in _path_edits(k, rebase)]


def edited_text(text: str, override_lines: list[str], section: list[str], data: dict,
                rebase: Callable[[str], str]) -> str:
    """The text with the spans of `_edits` replaced (from the end, so the marks stay right)."""
    root = yaml.compose(text, Loader=yaml.SafeLoader)
    if not isinstance(root, yaml.MappingNode) or root.flow_style:
        raise ValueError("the document is not a block mapping")
    out = text
    for start, end, new in sorted(_edits(text, root, override_lines, section, data, rebase), reverse=True):
        out = out[:start] + new + out[end:]
    return out


def identified_text(src_text: str, src: Path, dst: Path, overrides: Mapping[int, Mapping[str, Any]],
                    section: Mapping[str, Any], header: str,
                    formats: Mapping[str, Callable[[Any], str]] | None = None) -> tuple[str, bool]:
    """The copy's text: (text, comments kept). `overrides` node → drive-model keys, `section` the
    identification section, `header` comment lines (each starting '# ', the first HEADER_MARK)."""
    body = strip_header(src_text)
    data = yaml.safe_load(body)
    rebase = rebaser(src, dst)
    want = wanted_data(data, overrides, section, rebase)
    merged = want["carriages"]["overrides"]
    lines = [f"{flow(n)}: {flow(e)}" for n, e in merged.items()]
    sec = section_lines(section, formats or {})
    head = header.rstrip("\n") + "\n\n"
    try:
        text = head + edited_text(body, lines, sec, want, rebase)
        if yaml.safe_load(text) == want:
            return text, True
    except (ValueError, yaml.YAMLError):
        pass
    return head + yaml.safe_dump(want, sort_keys=False, default_flow_style=None, width=WIDTH), False


def node_table_data(data: dict, table: Mapping[int, Mapping[str, int]], rebase: Callable[[str], str]) -> dict:
    """The source document with `table` (node → serial_number/revision_number) merged into
    `drives.nodes` (other keys of an entry, nodes not in `table` kept), paths rebased."""
    out = copy.deepcopy(data)
    drives = out.setdefault("drives", {})
    nodes = {int(k) if isinstance(k, str) and k.strip().isdigit() else k: dict(v or {})
             for k, v in (drives.get("nodes") or {}).items()}
    for node, ident in table.items():
        nodes.setdefault(node, {}).update(ident)
    drives["nodes"] = dict(sorted(nodes.items(), key=lambda kv: (not isinstance(kv[0], int), kv[0])))
    return rebase_paths(out, rebase)


def _after_comments(text: str, i: int, col: int) -> int:
    """From the end of a line at `i`: past the comment-only lines after it indented more than `col` (the
    rest of a comment that runs on below its value)."""
    while i < len(text):
        nxt = _line_end(text, i + 1)
        line = text[i + 1:nxt]
        if not line.lstrip().startswith("#") or len(line) - len(line.lstrip()) <= col:
            return i
        i = nxt
    return i


def _node_table_edits(text: str, lines: list[str], rebase: Callable[[str], str]) -> list[tuple[int, int, str]]:
    """(start, end, replacement) spans: `drives.nodes` replaced by `lines` (or added), other paths rebased."""
    root = yaml.compose(text, Loader=yaml.SafeLoader)
    if not isinstance(root, yaml.MappingNode) or root.flow_style:
        raise ValueError("the document is not a block mapping")
    drv = _find(root, "drives")
    if drv is None or not isinstance(drv[1], yaml.MappingNode) or drv[1].flow_style or not drv[1].value:
        raise ValueError("drives is not a block mapping")
    dnode = drv[1]
    found = _find(dnode, "nodes")
    if found is None:
        col = dnode.value[0][0].start_mark.column
        end = _after_comments(text, _line_end(text, _content_end(dnode)), col)
        span = (end, end)
        edit = "\n" + " " * col + "nodes:" + "".join("\n" + " " * (col + 2) + ln for ln in lines)
    else:
        key, val = found
        if isinstance(val, yaml.MappingNode) and not val.flow_style and val.value:
            span = (val.start_mark.index, _line_end(text, _content_end(val)))
            edit = ("\n" + " " * val.start_mark.column).join(lines)
        else:   # `nodes: {}` or a flow mapping on the key's line: the block goes on the lines after
            if val.start_mark.line != key.start_mark.line:
                raise ValueError("drives.nodes: a flow value on its own line")
            span = (key.start_mark.index, _line_end(text, val.end_mark.index))
            col = key.start_mark.column
            edit = "nodes:" + "".join("\n" + " " * (col + 2) + ln for ln in lines)
    edits = [(span[0], span[1], edit)]
    for node in _path_key_nodes(root):
        edits += [e for e in _path_edits(node, rebase) if not span[0] <= e[0] < max(span[1], span[0] + 1)]
    return edits


def node_table_text(src_text: str, src: Path, dst: Path, table: Mapping[int, Mapping[str, int]],
                    note: str) -> tuple[str, bool]:
    """The copy's text with `table` merged into `drives.nodes` (see node_table_data) and the comment
    `note` above the entries: (text, comments kept). As `identified_text`, the edit is made on the text
    and kept only when it reads back as exactly the data wanted; else the data is dumped whole."""
    data = yaml.safe_load(src_text)
    rebase = rebaser(src, dst)
    want = node_table_data(data, table, rebase)
    lines = [f"# {note}"] + [f"{flow(n)}: {flow(e)}" for n, e in want["drives"]["nodes"].items()]
    try:
        out = src_text
        for start, end, new in sorted(_node_table_edits(src_text, lines, rebase), reverse=True):
            out = out[:start] + new + out[end:]
        if yaml.safe_load(out) == want:
            return out, True
    except (ValueError, yaml.YAMLError):
        pass
    return yaml.safe_dump(want, sort_keys=False, default_flow_style=None, width=WIDTH), False


def write_text(path: Path, text: str) -> Path:
    """Write `text` to path.part, flush it to disk, rename it onto path; UserError (exit 1) if the disk
    refuses (the .part is removed)."""
    part = part_of(path)
    remove_stale(part)
    try:
        with open(part, "x", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(part, path)
    except OSError as exc:
        try:
            part.unlink()
        except OSError:
            pass
        raise UserError(f"cannot write {path}: {exc.strerror or exc}", 1) from None
    return path


__all__ = ["HEADER_MARK", "MODEL_KEYS", "PATH_KEYS", "flow", "identified_text", "model_entry", "node_table_data",
           "node_table_text", "rebase_paths", "rebaser", "section_lines", "strip_header", "wanted_data", "write_text",
           "yaml_number"]
