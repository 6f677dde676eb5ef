"""Regenerate companion/dialect: patch pymavlink's bundled common.xml, then run mavgen.

pymavlink 2.4.50 (the newest on PyPI when this was written) bundles a common.xml whose
MISSION_CURRENT, MISSION_COUNT and MISSION_ACK lack the plan-id extension fields that PX4
sends. This script copies minimal.xml / standard.xml unchanged and common.xml with those
fields added exactly as the current MAVLink spec (mavlink/mavlink
message_definitions/v1.0/common.xml) defines them - names, types and order:

    MISSION_CURRENT (42): ... mission_mode, + uint32 mission_id, fence_id, rally_points_id
    MISSION_COUNT   (44): ... mission_type, + uint32 opaque_id
    MISSION_ACK     (47): ... mission_type, + uint32 opaque_id

All are after <extensions/>, so the CRC extra of each message is unchanged and any
MAVLink 2 reader with the old definition still accepts the frames (it ignores the tail).

Command (from the repository root):

    .venv/bin/python -m companion.mavlink.dialect.make_dialect

It writes companion/dialect/xml/*.xml and companion/dialect/mavlink_v2.py, the latter with
    python -m pymavlink.tools.mavgen --lang=Python3 --wire-protocol=2.0 \
        --output=companion/dialect/mavlink_v2 companion/dialect/xml/common.xml
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML_DIR = HERE / "xml"
OUTPUT = HERE / "mavlink_v2"  # mavgen appends .py

# message name -> (name of the field after which to insert, fields to add)
ADDITIONS = {
    "MISSION_CURRENT": ("mission_mode", [
        ("uint32_t", "mission_id", "Id of the on-vehicle mission plan, 0 if ids are unsupported or no mission "
         "is loaded; equals the opaque_id of MISSION_ACK on upload and MISSION_COUNT on download."),
        ("uint32_t", "fence_id", "Id of the on-vehicle fence plan, 0 if unsupported or none."),
        ("uint32_t", "rally_points_id", "Id of the on-vehicle rally point plan, 0 if unsupported or none."),
    ]),
    "MISSION_COUNT": ("mission_type", [
        ("uint32_t", "opaque_id", "Id of the on-vehicle plan being downloaded (0 on upload, 0 if unsupported); "
         "the vehicle streams the current ids in MISSION_CURRENT."),
    ]),
    "MISSION_ACK": ("mission_type", [
        ("uint32_t", "opaque_id", "Id of the new on-vehicle plan, sent on upload completion (0 on download, "
         "0 if unsupported)."),
    ]),
}


def stock_xml_dir() -> Path:
    import pymavlink
    return Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def patch_common(text: str) -> str:
    for message, (after, fields) in ADDITIONS.items():
        m = re.search(r'<message id="\d+" name="%s">.*?</message>' % message, text, re.S)
        if m is None:
            raise SystemExit(f"{message} not found in common.xml")
        block = m.group(0)
        if "<extensions/>" not in block:
            raise SystemExit(f"{message} has no <extensions/> marker; cannot add extension fields")
        if any(f'name="{name}"' in block for _, name, _ in fields):
            continue  # this pymavlink already has them
        anchor = re.search(r'( *)<field [^>]*name="%s"[^>]*>.*?</field>\n' % after, block, re.S)
        if anchor is None:
            raise SystemExit(f"{message}.{after} not found in common.xml")
        indent = anchor.group(1)
        new = "".join(f'{indent}<field type="{t}" name="{n}">{d}</field>\n' for t, n, d in fields)
        block = block[:anchor.end()] + new + block[anchor.end():]
        text = text[:m.start()] + block + text[m.end():]
    return text


def main() -> int:
    src = stock_xml_dir()
    XML_DIR.mkdir(exist_ok=True)
    for name in ("minimal.xml", "standard.xml"):
        shutil.copyfile(src / name, XML_DIR / name)
    (XML_DIR / "common.xml").write_text(patch_common((src / "common.xml").read_text()))
    cmd = [sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=Python3", "--wire-protocol=2.0",
           f"--output={OUTPUT}", str(XML_DIR / "common.xml")]
    print(" ".join(cmd))
    return subprocess.call(cmd, env=dict(os.environ))


if __name__ == "__main__":
    sys.exit(main())
