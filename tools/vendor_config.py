"""A robot YAML for 16 drives of the simulator's second drive type (`cdpr sim --vendor other`): its
identity in `drives.expect_identity` and its EDS (drivers/sim/objects.py `OTHER`, written beside the
YAML) as `drives.eds`. The tests and `tools/bench/bench_cycle.py` run the other vendor's drives on it."""
from __future__ import annotations

import re
from pathlib import Path

from drivers.sim.objects import OTHER, eds_text

CONFIG = Path(__file__).resolve().parents[1] / "config" / "skatebot.yaml"


def other_vendor_yaml(text: str, eds: str) -> str:
    """Robot YAML text with the other vendor's identity and `drives.eds: EDS` (line edits, comments kept)."""
    text, n1 = re.subn(r"(?m)^(    vendor_id:\s*)0x[0-9A-Fa-f]+", rf"\g<1>0x{OTHER.vendor_id:08X}", text)
    text, n2 = re.subn(r"(?m)^(    product_code:\s*)0x[0-9A-Fa-f]+", rf"\g<1>0x{OTHER.product_code:08X}", text)
    if not (n1 == n2 == 1 and text.count("\ndrives:\n") == 1):
        raise ValueError("robot YAML: no single drives.expect_identity to edit")
    return text.replace("\ndrives:\n", f"\ndrives:\n  eds: {eds}\n")


def other_vendor_config(folder: Path, base: Path = CONFIG) -> Path:
    """A copy of `base` for the other vendor's drives in `folder`, with their EDS beside it."""
    (folder / OTHER.eds_file).write_text(eds_text(OTHER))
    path = folder / f"{base.stem}-other.yaml"
    path.write_text(other_vendor_yaml(base.read_text(), OTHER.eds_file))
    return path
