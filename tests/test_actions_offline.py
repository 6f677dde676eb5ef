"""`companion plan` lists the mission's actions; `companion replay` compares them with the commands in a log."""
import subprocess
import sys
from dataclasses import replace

import pytest

from companion.logs.flightlog import LoggedCommand
from companion.logs.offline import plan_offline
from companion.logs.reader import read_log
from companion.logs.replay import compare_actions
from companion.mission.files import read_mission
from shared_data import shared_file


def test_plan_offline_places_the_survey_actions_with_time_and_position():
    m = read_mission(shared_file("missions/qgroundcontrol_sample_with_survey.plan"))
    off = plan_offline(m, ["tvp"])
    acts = off.result("tvp").actions
    assert [s.action.item.seq for s in acts] == [0, 2, 4, 9, 12]
    assert acts[-1].t == pytest.approx(off.result("tvp").total_time, abs=0.05)   # after the last waypoint
    lines = off.actions_lines()
    assert len(lines) == 5 and "DO_SET_CAM_TRIGG_DIST (25, 0, 1, 0)" in lines[1] and "after item 1" in lines[1]
    row = off.to_json()["results"][0]
    assert [a["params"][0] for a in row["actions"] if a["command"] == 206] == [25, 25, 25, 0]


def test_companion_plan_prints_the_actions(tmp_path):
    path = shared_file("missions/qgroundcontrol_sample_with_survey.plan")
    out = subprocess.run([sys.executable, "-m", "companion.cli", "plan", str(path), "--allocator", "tvp"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "mission actions (5)" in out.stdout and out.stdout.count("DO_SET_CAM_TRIGG_DIST") == 4


def test_replay_finds_that_the_old_companion_sent_no_camera_command_and_matches_sent_ones():
    log = read_log(shared_file("px4-sitl/survey-companion.tlog"))
    off = plan_offline(log.mission, ["tvp"], autopilot=log.autopilot, origin=log.origin or log.home)
    matches, extra = compare_actions(log, off)
    assert [m.seq for m in matches] == [2, 4, 9, 12] and all(m.received_t is None for m in matches)
    # the same log had the vehicle received the first two (and one the mission does not hold)
    t = log.start_time + 50
    log2 = replace(log, commands=[LoggedCommand(t, (1, 191), (1, 1), 206, (25, 0, 1, 0, 0, 0, 0), result=0),
                                  LoggedCommand(t + 5, (1, 191), (1, 1), 206, (25, 0, 1, 0, 0, 0, 0), result=0),
                                  LoggedCommand(t + 6, (1, 191), (1, 1), 183, (9, 1500, 0, 0, 0, 0, 0))])
    matches, extra = compare_actions(log2, off)
    assert [m.received_t is not None for m in matches] == [True, True, False, False]
    assert matches[0].result == "ACCEPTED" and matches[0].received_t == pytest.approx(50)
    assert [c.command for c in extra] == [183]
