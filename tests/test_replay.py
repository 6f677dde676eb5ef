"""`companion plan` and `companion replay`: tables, JSON, report files and their PNGs."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from browser_check import distinct_colours
from sim_clock import sim_clock  # noqa: F401  (fixture)

from companion.cli import main as cli
from companion.logs.offline import plan_offline
from companion.logs.reader import read_log, read_mission
from companion.logs.replay import FIG_DPI, FIG_SIZE_IN, write_report

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
PIXELS = (int(FIG_SIZE_IN[0] * FIG_DPI), int(FIG_SIZE_IN[1] * FIG_DPI))
FAST = ["--allocator", "tvp", "--allocator", "bgd"]


def shared(rel: str) -> Path:
    p = DATA / rel
    if not p.exists():
        pytest.skip(f"shared file {rel} not present (../shared/data is absent on this machine)")
    return p


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from the PNG's IHDR chunk; fails on anything that is not a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def assert_real_plot(path: Path) -> None:
    import matplotlib.image as mpimg
    assert path.stat().st_size > 5000
    assert png_size(path) == PIXELS
    img = mpimg.imread(path)
    assert img.shape[:2] == (PIXELS[1], PIXELS[0])
    # something was drawn: more than a blank canvas and axes (many distinct colours)
    assert distinct_colours((img[..., :3] * 255).astype(np.uint8)) > 50


def test_plan_command_table_and_json(tmp_path, capsys):
    out = tmp_path / "plan.json"
    png = tmp_path / "plan.png"
    rc = cli(["plan", str(shared("missions/qgroundcontrol_sample.plan")), *FAST, "--json", str(out), "--plot", str(png)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "tvp" in text and "bgd" in text and "IMAGE_START_CAPTURE" in text
    doc = json.loads(out.read_text())
    rows = {r["allocator"]: r for r in doc["results"]}
    assert set(rows) == {"tvp", "bgd"} and doc["items"] == 6 and doc["autopilot"] == "px4"
    for r in rows.values():
        assert r["segments"] == len(r["durations_s"]) == 4  # takeoff leg (1) + 3 waypoint segments
        assert r["total_time_s"] == pytest.approx(sum(r["durations_s"]), rel=1e-9)
        assert 0 < r["peak_speed_mps"] <= 5.0 + 1e-6 and 0 < r["peak_accel_mps2"] <= 2.5 + 1e-6
    # BGD minimises J at TVP's total time: it can only be as good or better
    assert rows["bgd"]["cost"] <= rows["tvp"]["cost"] * (1 + 1e-9)
    assert_real_plot(png)


def test_plan_command_on_the_mission_inside_a_tlog(capsys):
    rc = cli(["plan", str(shared("tlogs/arducopter-auto-37items-2021-12-08.tlog")), "--allocator", "tvp"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "37 items, ardupilot conventions" in text
    assert "item 0 is ArduPilot's home position" in text
    assert " 35 " in text.splitlines()[4]  # 1 takeoff segment + 34 waypoint segments


@pytest.mark.parametrize("rel, pattern", [
    ("missions/qgroundcontrol_sample_wrong_mission_version.plan", "mission version 7"),
    ("missions/ardupilot_cmac_copter_circuit.txt", "DO_JUMP"),
    ("tlogs/arducopter-modes-2021-12-02.tlog", "no mission transfer"),
])
def test_plan_command_refuses_with_one_line(rel, pattern, capsys):
    rc = cli(["plan", str(shared(rel))])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and pattern in err and err.startswith("companion plan: ") and "\n" not in err
    assert "Traceback" not in err


def test_plan_command_missing_file(tmp_path, capsys):
    assert cli(["plan", str(tmp_path / "none.plan")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_replay_report_for_the_37_item_log(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = cli(["replay", str(shared("tlogs/arducopter-auto-37items-2021-12-08.tlog")), "--report", str(out), *FAST])
    assert rc == 0
    report = (out / "report.md").read_text()
    for name in ("map.png", "speed.png", "allocation.png"):
        assert f"]({name})" in report
        assert_real_plot(out / name)
    assert "| tvp |" in report and "| bgd |" in report
    assert "Flown path (LOCAL_POSITION_NED): 648 samples" in report
    assert "Mission: 37 items" in report


def test_replay_without_mission_still_reports_flown_path(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = cli(["replay", str(shared("tlogs/apm-mavlink1-2013-10-13.tlog")), "--report", str(out)])
    err = capsys.readouterr().err
    assert rc == 0 and "no mission transfer" in err and "flown path only" in err
    report = (out / "report.md").read_text()
    assert "GLOBAL_POSITION_INT" in report and "LOITER" in report
    assert not (out / "allocation.png").exists()
    assert_real_plot(out / "map.png")
    assert_real_plot(out / "speed.png")


def test_replay_bad_log_is_one_sentence(tmp_path, capsys):
    p = tmp_path / "x.tlog"
    p.write_bytes(b"not a log" * 100)
    assert cli(["replay", str(p), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no readable MAVLink messages" in err and "\n" not in err


def test_report_from_mission_file_only(tmp_path):
    m = read_mission(shared("missions/qgroundcontrol_sample_with_survey.plan"))
    off = plan_offline(m, ["tvp", "optimal"])
    report = write_report(tmp_path, offline=off, title="survey")
    text = report.read_text()
    assert "| optimal |" in text and "Log:" not in text
    assert_real_plot(tmp_path / "allocation.png")
    # the optimal allocator's J at TVP's total time is never above TVP's
    assert off.result("optimal").cost <= off.result("tvp").cost * (1 + 1e-9)
    assert off.result("tvp").segments == off.result("optimal").segments == 7


def test_flown_path_in_report_agrees_with_plan_frame(tmp_path):
    """Same origin for plan and flown path: a log's home is the plan's origin."""
    log = read_log(shared("tlogs/arducopter-auto-37items-2021-12-08.tlog"))
    off = plan_offline(log.mission, ["tvp"], autopilot=log.autopilot)
    assert off.origin == pytest.approx(log.home)
    first = off.route.targets[0].position  # takeoff ground point below home
    assert np.linalg.norm(first[:2]) < 1.0


# ------------------------------------------------------------------ a logged mission flown again in the sim

def _short_px4_log(path: Path) -> Path:
    """A PX4 log: GCS uploads takeoff 5 m, two waypoints 10 m apart, land; an L-shaped local track."""
    from companion.mavlink.dialect import mavlink as d
    lat0, lon0, alt0 = 47.397742, 8.545594, 488.0
    buf, t = bytearray(), 1_700_000_000.0
    enc = {}

    def send(src, msg, dt=0.01):
        nonlocal t
        if src not in enc:
            enc[src] = d.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        t += dt
        buf.extend(struct.pack(">Q", int(t * 1e6)) + msg.pack(enc[src]))

    veh, gcs = (1, 1), (255, 190)
    send(veh, d.MAVLink_heartbeat_message(2, 12, 128 | 1, 4 << 16 | 4 << 24, 4, 3))
    send(veh, d.MAVLink_home_position_message(int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1e3), 0, 0, 0,
                                              [1, 0, 0, 0], 0, 0, 0, 0))
    items = [(22, 0.0, 0.0, 5.0), (16, lat0 + 9e-5, lon0, 5.0), (16, lat0 + 9e-5, lon0 + 1.3e-4, 5.0),
             (21, lat0 + 9e-5, lon0 + 1.3e-4, 0.0)]
    send(gcs, d.MAVLink_mission_count_message(1, 1, len(items), 0, 0))
    for s, (cmd, la, lo, al) in enumerate(items):
        send(veh, d.MAVLink_mission_request_int_message(255, 190, s, 0))
        send(gcs, d.MAVLink_mission_item_int_message(1, 1, s, 3, cmd, 0, 1, 0, 0, 0, float("nan"),
                                                     int(round(la * 1e7)), int(round(lo * 1e7)), al, 0))
    send(veh, d.MAVLink_mission_ack_message(255, 190, 0, 0, 0))
    for k in range(100):
        f = k / 99
        send(veh, d.MAVLink_local_position_ned_message(k * 200, 10 * min(1, 2 * f), 10 * max(0, 2 * f - 1), -5.0,
                                                       0, 0, 0), dt=0.2)
    path.write_bytes(bytes(buf))
    return path


@pytest.mark.usefixtures("sim_clock")
def test_replay_into_sim_flies_the_logged_mission_again(tmp_path, capsys):
    pytest.importorskip("companion.flight.app", reason="the companion app has not landed")
    pytest.importorskip("companion.sim", reason="the simulated autopilot has not landed")
    log_path = _short_px4_log(tmp_path / "short.tlog")
    out = tmp_path / "rep"
    rc = cli(["replay", str(log_path), "--report", str(out), "--into-sim", "--allocator", "tvp",
              "--sim-timeout", "90"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "waypoints reached 3/3" in text
    # the companion's own tlog of the sim flight holds the same mission as the original log
    original = read_log(log_path).require_mission()
    again = read_log(out / "sim-flight.tlog")
    assert [it.command for it in again.require_mission().items] == [it.command for it in original.items]
    assert [it.wire_xy() for it in again.mission.items] == [it.wire_xy() for it in original.items]
    assert again.setpoints is not None and len(again.setpoints) > 100  # what the companion streamed
    # the tracks agree: the logged L shape, flown again (EKF frames, no global reference in the log)
    line = next(l for l in text.splitlines() if l.startswith("original vs sim track"))
    median = float(line.split("median ")[1].split(" m")[0])
    assert median < 3.0
    report = (out / "report.md").read_text()
    assert "Flown again in the simulated autopilot" in report
    assert_real_plot(out / "map.png")
