"""`companion demo` end to end, as a new user runs it: exit 0, a summary, a PNG and a .tlog
that pymavlink reads back with the companion's setpoints in it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil


@pytest.mark.slow(40)
def test_demo_px4_exits_0_and_writes_png_and_tlog(tmp_path):
    exe = Path(sys.executable).with_name("companion")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "companion.cli"]
    proc = subprocess.run(cmd + ["demo", "--out", str(tmp_path), "--quiet"], capture_output=True, text=True,
                          timeout=150)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "waypoints reached 5/5" in out and "tracking error" in out and "planning time" in out
    assert "allocator         asked timeopt, flown timeopt" in out
    # the pilot's figures: faster than stopping at every point, on the drawn lines
    sg = next(line for line in out.splitlines() if line.strip().startswith("flight time"))
    ratio = float(sg.rsplit("(", 1)[1].split("x")[0])
    assert ratio < 1.0, sg
    corr = next(line for line in out.splitlines() if line.strip().startswith("corridor"))
    assert float(corr.split()[1]) <= 2.0 + 1e-6, corr
    png, tlog = tmp_path / "demo_path.png", tmp_path / "demo.tlog"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = mavutil.mavlink_connection(str(tlog))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"SET_POSITION_TARGET_LOCAL_NED", "MISSION_ITEM_INT", "HEARTBEAT", "COMMAND_ACK"} <= kinds
    # report.html: the simulator's ground truth put on the tlog's clock gives the tracking RMS the
    # demo measured on the simulator's own clock (a clock offset of 0.1 s at 5 m/s would add ~0.5 m)
    page = (tmp_path / "report.html").read_text()
    truth_rms = float(out.split("(companion's view); RMS ")[1].split()[0])
    row = page.split("tracking RMS (ground truth vs setpoints)</td><td>")[1]
    assert abs(float(row.split()[0]) - truth_rms) < 0.2, (row[:20], truth_rms)


def test_demo_refuses_a_bad_mission_file_in_one_sentence(tmp_path):
    bad = tmp_path / "broken.plan"
    bad.write_text("{ not json")
    exe = Path(sys.executable).with_name("companion")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "companion.cli"]
    proc = subprocess.run(cmd + ["demo", "--mission", str(bad), "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout.startswith("error: ") and "Traceback" not in proc.stdout + proc.stderr
