"""Mission files: the shared real samples, round trips, and one clear refusal per bad file."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from shared_data import shared_file

from companion.mission.files import (
    MissionFileError,
    for_autopilot,
    is_home_item,
    parse_plan,
    parse_wpl,
    read_mission,
    sniff_format,
    write_plan,
    write_wpl,
)
from companion.mission.model import Mission, MissionItem


def sample(name: str) -> Path:
    return shared_file("missions", name)


# ------------------------------------------------------------------ real samples

def test_qgc_sample_plan_items_params_and_home():
    m = read_mission(sample("qgroundcontrol_sample.plan"))
    assert [it.command for it in m.items] == [22, 16, 2000, 16, 16, 20]
    assert [it.frame for it in m.items] == [3, 3, 2, 3, 3, 2]
    assert [it.seq for it in m.items] == list(range(6))
    assert m.items[0].current == 1 and all(it.current == 0 for it in m.items[1:])
    takeoff = m.items[0]
    assert takeoff.param1 == 15 and math.isnan(takeoff.param4)  # null -> NaN
    assert (takeoff.x, takeoff.y, takeoff.z) == (47.3977507, 8.5456075, 50)
    assert m.items[3].x == pytest.approx(47.39827377) and m.items[3].y == pytest.approx(8.54660532)
    assert m.home == pytest.approx((47.3977507, 8.5456075, 488.93101752001763))
    assert not is_home_item(m.items[0])


def test_survey_plan_is_read_through_its_expanded_items():
    path = sample("qgroundcontrol_sample_with_survey.plan")
    m = read_mission(path)
    doc = json.loads(path.read_text())
    sub = doc["mission"]["items"][1]["TransectStyleComplexItem"]["Items"]
    assert len(m) == 1 + len(sub) == 13
    assert m.items[0].command == 530
    waypoints = [it for it in m.items if it.command == 16]
    transect = doc["mission"]["items"][1]["TransectStyleComplexItem"]["VisualTransectPoints"]
    assert [(w.x, w.y) for w in waypoints] == [tuple(p) for p in transect]
    assert sum(it.command == 206 for it in m.items) == 4  # camera trigger distance items kept in place


def test_structure_scan_without_expansion_is_refused_with_what_to_do():
    with pytest.raises(MissionFileError, match=r"structure scan.*does not store.*upload the plan"):
        read_mission(sample("qgroundcontrol_sample_with_structured_scan.plan"))


def test_wrong_mission_version_is_refused_and_says_so():
    with pytest.raises(MissionFileError) as e:
        read_mission(sample("qgroundcontrol_sample_wrong_mission_version.plan"))
    msg = str(e.value)
    assert "mission version 7" in msg and "version 2" in msg and "QGroundControl" in msg


def test_plan_without_mission_is_refused():
    with pytest.raises(MissionFileError, match="holds no mission"):
        read_mission(sample("qgroundcontrol_sample_without_mission.plan"))


def test_mission_planner_sample_is_px4_style_without_home():
    m = read_mission(sample("mission_planner_sample.txt"))
    assert [it.command for it in m.items] == [22, 16, 16, 20]
    assert all(it.frame == 5 for it in m.items)
    assert m.items[1].x == 47.3977992 and m.items[1].y == 8.5454669 and m.items[1].z == 15
    assert m.home is None and not is_home_item(m.items[0])


def test_ardupilot_circuit_keeps_home_item_and_sets_home():
    m = read_mission(sample("ardupilot_cmac_copter_circuit.txt"))
    assert len(m) == 7 and is_home_item(m.items[0])
    assert m.home == pytest.approx((-35.363262, 149.165237, 584.080017))
    assert m.items[1].command == 22 and m.items[1].z == 20
    jump = m.items[6]
    assert jump.command == 177 and jump.param1 == 2 and jump.param2 == -1


def test_format_is_sniffed_from_content_not_extension(tmp_path):
    src = sample("qgroundcontrol_sample.plan")
    odd = tmp_path / "mission.txt"
    odd.write_bytes(src.read_bytes())
    assert sniff_format(odd) == "plan"
    assert read_mission(odd).same_items(read_mission(src))
    wpl = tmp_path / "wpl.plan"
    wpl.write_bytes(sample("mission_planner_sample.txt").read_bytes())
    assert sniff_format(wpl) == "wpl" and len(read_mission(wpl)) == 4


# ------------------------------------------------------------------ conversions and round trips

def test_for_autopilot_adds_or_drops_home_item():
    plan = read_mission(sample("qgroundcontrol_sample.plan"))
    ap = for_autopilot(plan, "ardupilot")
    assert len(ap) == len(plan) + 1 and is_home_item(ap.items[0])
    assert (ap.items[0].x, ap.items[0].y, ap.items[0].z) == pytest.approx(plan.home)
    assert [it.seq for it in ap.items] == list(range(len(ap)))
    assert all(a.same_as(b) for a, b in zip(ap.items[1:], plan.items))
    back = for_autopilot(ap, "px4")
    assert back.same_items(plan)
    circuit = read_mission(sample("ardupilot_cmac_copter_circuit.txt"))
    assert for_autopilot(circuit, "ardupilot").same_items(circuit)
    assert for_autopilot(circuit, "px4").items[0].command == 22


def test_ardupilot_upload_needs_a_home():
    m = Mission(items=[MissionItem(seq=0, frame=3, command=22, z=10)], source="x.txt")
    with pytest.raises(MissionFileError, match="no home position"):
        for_autopilot(m, "ardupilot")


def test_wpl_and_plan_round_trip(tmp_path):
    for name in ("qgroundcontrol_sample.plan", "qgroundcontrol_sample_with_survey.plan"):
        m = read_mission(sample(name))
        write_wpl(m, tmp_path / "a.txt")
        w = read_mission(tmp_path / "a.txt")
        assert w.same_items(m)  # NaN params survive as nan
        write_plan(m, tmp_path / "a.plan")
        p = read_mission(tmp_path / "a.plan")
        assert p.same_items(m) and p.home == pytest.approx(m.home)
    circuit = read_mission(sample("ardupilot_cmac_copter_circuit.txt"))
    write_plan(circuit, tmp_path / "c.plan", firmware="ardupilot")
    c = read_mission(tmp_path / "c.plan")
    assert len(c) == len(circuit) - 1 and c.home == pytest.approx(circuit.home)
    assert for_autopilot(c, "ardupilot").same_items(circuit)


# ------------------------------------------------------------------ generated bad files

GOOD_PLAN = {"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": [
    {"type": "SimpleItem", "command": 22, "frame": 3, "autoContinue": True,
     "params": [0, 0, 0, None, 47.0, 8.0, 20]}], "plannedHomePosition": [47.0, 8.0, 400.0]}}


def _plan_with(tmp_path, mutate) -> Path:
    doc = json.loads(json.dumps(GOOD_PLAN))
    mutate(doc)
    p = tmp_path / "bad.plan"
    p.write_text(json.dumps(doc))
    return p


def test_good_generated_plan_reads(tmp_path):
    m = read_mission(_plan_with(tmp_path, lambda d: None))
    assert len(m) == 1 and m.items[0].z == 20


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d.update(fileType="GeoFence"), r"fileType 'GeoFence', not 'Plan'"),
    (lambda d: d.update(fileType="Mission"), r"old QGroundControl \.mission file"),
    (lambda d: d.update(version=2), r"file version 2.*supports version 1"),
    (lambda d: d["mission"].pop("version"), r"mission version None"),
    (lambda d: d["mission"].update(items={}), r"no 'items' list"),
    (lambda d: d["mission"]["items"][0].update(type="Weird"), r"type 'Weird'"),
    (lambda d: d["mission"]["items"][0].pop("command"), r"lacks command"),
    (lambda d: d["mission"]["items"][0].update(command="takeoff"), r"command 'takeoff', not a MAV_CMD"),
    (lambda d: d["mission"]["items"][0].update(params=[0, 0, 0]), r"expected a list of 7"),
    (lambda d: d["mission"]["items"][0]["params"].__setitem__(2, "x"), r"param3 is 'x'"),
    (lambda d: d["mission"]["items"][0]["params"].__setitem__(4, 147.0), r"not a position on Earth"),
    (lambda d: d["mission"].update(plannedHomePosition=[1, 2]), r"plannedHomePosition .* expected \[lat, lon, alt\]"),
    (lambda d: d["mission"]["items"].append({"type": "ComplexItem", "complexItemType": "survey", "version": 5,
                                             "TransectStyleComplexItem": {}}), r"survey without its expanded"),
    (lambda d: d["mission"]["items"].append({"type": "ComplexItem", "complexItemType": "CorridorScan",
                                             "TransectStyleComplexItem": {"Items": [
                                                 {"type": "SimpleItem", "command": 16, "frame": 3,
                                                  "params": [0, 0, 0, 0, 47.1, 8.1, 20]}]}}), None),
    (lambda d: d["mission"]["items"].append({"type": "ComplexItem", "complexItemType": "spiral"}),
     r"type 'spiral', which this reader does not know"),
])
def test_bad_plans_refused_with_one_sentence(tmp_path, mutate, pattern):
    path = _plan_with(tmp_path, mutate)
    if pattern is None:  # a corridor scan is read through its items
        assert [it.command for it in read_mission(path).items] == [22, 16]
        return
    with pytest.raises(MissionFileError, match=pattern) as e:
        read_mission(path)
    msg = str(e.value)
    assert msg.count("; ") >= 1 and "\n" not in msg  # what was wrong; what to do


@pytest.mark.parametrize("body, pattern", [
    ("QGC WPL 100\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t3\t1\n", r"'QGC WPL 100'.*supports 'QGC WPL 110'"),
    ("QGC WPL 110\n", r"no mission items"),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t1\t2\t3\t1\n", r"line 2 has 11 fields, expected 12"),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\tabc\t2\t3\t1\n", r"line 2: LAT is 'abc', not a number"),
    ("QGC WPL 110\n0\t1\t0\tXX\t0\t0\t0\t0\t1\t2\t3\t1\n", r"CMD is 'XX', not an integer"),
    ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t3\t1\n2\t0\t3\t16\t0\t0\t0\t0\t1\t2\t3\t1\n",
     r"line 3 has index 2 where 1 was expected"),
    ("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\t0\t91\t2\t3\t1\n", r"not a position on Earth"),
    ("QGC WPL 110\n0\t1\t3\t99999\t0\t0\t0\t0\t1\t2\t3\t1\n", r"outside MAVLink's range"),
])
def test_bad_wpl_refused(tmp_path, body, pattern):
    p = tmp_path / "bad.txt"
    p.write_text(body)
    with pytest.raises(MissionFileError, match=pattern):
        read_mission(p)


def test_wpl_tolerates_crlf_blank_lines_and_float_integers():
    m = parse_wpl("QGC WPL 110\r\n\r\n0\t1\t0\t16\t0\t0\t0\t0\t-35.1\t149.1\t584.0\t1\r\n"
                  "1\t0\t3\t22.000000\t0\t0\t0\t0\t-35.1\t149.1\t20\t1\r\n")
    assert [it.command for it in m.items] == [16, 22] and m.home == (-35.1, 149.1, 584.0)


@pytest.mark.parametrize("content, pattern", [
    (b"", r"is empty"),
    (b"\x00\x01garbage bytes", r"neither a QGroundControl \.plan"),
    (b"{ not json", r"not valid JSON \(line 1"),
    (b"[1, 2]", r"not a QGroundControl plan object"),
    (b"QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t\xff\t1\n", r"not UTF-8"),
])
def test_unreadable_files(tmp_path, content, pattern):
    p = tmp_path / "f.plan"
    p.write_bytes(content)
    with pytest.raises(MissionFileError, match=pattern):
        read_mission(p)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(MissionFileError, match="no such file"):
        read_mission(tmp_path / "nope.plan")
    with pytest.raises(MissionFileError, match="is a directory"):
        read_mission(tmp_path)


def test_parse_plan_accepts_text_directly():
    m = parse_plan(json.dumps(GOOD_PLAN))
    assert m.home == (47.0, 8.0, 400.0) and m.items[0].command == 22
