"""The companion as a service: `companion run --config FILE` (TOML, flags win), a new folder per
flight in the log directory with the oldest removed past a size limit, and SIGTERM (systemctl stop)
handled like Ctrl-C: stream stopped, hold requested, tlog + report + summary written."""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import pytest

from companion.cli import main
from companion.commands import run as run_cmd
from companion.commands.config import ConfigError, load_config
from companion.logs.flight_dirs import flight_dirs, new_flight_dir, prune
from companion.sim import SimAutopilot

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from browser_check import blank_fraction, need_chromium, open_page  # noqa: E402
from signal_flight import signal_mid_flight  # noqa: E402
from test_companion_app import square, upload  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _args(*argv):
    p = argparse.ArgumentParser()
    run_cmd.add_arguments(p)
    return p.parse_args(list(argv))


@pytest.mark.parametrize("text, says", [
    ("conect = 'udpin:0.0.0.0:14540'\n", "unknown key 'conect'; the keys are connect"),
    ("[limits]\nvmaxx = 3\n", "unknown key 'vmaxx' in [limits]"),
    ("rate = 'fast'\n", "rate must be a number, not 'fast'"),
    ("rate = 500\n", "rate = 500 is out of range; use 2..200"),
    ("arm = 1\n", "arm must be true or false"),
    ("allocator = 'fastest'\n", "allocator = 'fastest' is not one of timeopt"),
    ("[log]\nmax_mb = -1\n", "log.max_mb = -1 is out of range"),
    ("limits = 3\n", "limits must be a table"),
    ("rate = \n", "not valid TOML"),
    ("target_system = 1.5\n", "target_system must be a whole number"),
])
def test_config_mistakes_are_one_sentence_and_exit_2(tmp_path, capsys, text, says):
    cfg = tmp_path / "companion.toml"
    cfg.write_text(text)
    assert main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and str(cfg) in err[0], err


def test_missing_config_file_and_missing_connection(tmp_path, capsys):
    assert main(["run", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "no such config file" in capsys.readouterr().err
    cfg = tmp_path / "c.toml"
    cfg.write_text("rate = 20\n")
    assert main(["run", "--config", str(cfg)]) == 2
    assert "no connection: pass --connect URL" in capsys.readouterr().err


def test_flags_override_the_file_and_the_file_overrides_defaults(tmp_path):
    cfg = tmp_path / "etc" / "companion.toml"
    cfg.parent.mkdir()
    cfg.write_text("connect = 'udpin:0.0.0.0:14550'\nallocator = 'tvp'\ncorridor = 3.0\nrate = 20\narm = true\n"
                   "signing_key = 'key.bin'\n[limits]\nvmax = 4.0\nv_up = 1.5\n[log]\ndirectory = 'flights'\nmax_mb = 50\n")
    s = run_cmd.settings(_args("--config", str(cfg), "--corridor", "1.5", "--connect", "udpin:0.0.0.0:14540"))
    assert s["corridor"] == 1.5 and s["connect"] == "udpin:0.0.0.0:14540"        # flags
    assert s["rate"] == 20.0 and s["allocator"] == "tvp" and s["arm"] is True       # file
    assert s["vmax"] == 4.0 and s["v_up"] == 1.5 and s["log_max_mb"] == 50.0
    assert s["stray"] == 8.0 and s["amax"] is None                                  # defaults
    assert s["log_dir"] == str(cfg.parent / "flights") and s["signing_key"] == str(cfg.parent / "key.bin")
    assert load_config(REPO / "deploy" / "companion.toml")["connect"]               # the shipped example loads


def test_the_example_config_has_every_key_documented():
    text = (REPO / "deploy" / "companion.toml").read_text()
    from companion.commands.config import LIMITS, LOG, TOP
    for key in [*TOP, *LIMITS, *LOG]:
        assert f"{key} =" in text, key
    with pytest.raises(ConfigError):
        load_config(REPO / "deploy" / "companion.service")   # not TOML: refused, not half-read


def test_flight_folders_oldest_removed_past_the_limit(tmp_path):
    root = tmp_path / "flights"
    made = [new_flight_dir(root, now=1_800_000_000 + k) for k in range(4)]
    made.append(new_flight_dir(root, now=1_800_000_003))    # same second: a -2 suffix
    assert made[-1].name == made[3].name + "-2"
    (root / "keep-me").mkdir()                              # not a flight folder: never touched
    for p in made:
        (p / "flight.tlog").write_bytes(b"x" * 1000)
    assert flight_dirs(root) == made
    removed = prune(root, 2500, keep=made[0])               # the flight in progress survives
    assert removed == made[1:4]
    assert sorted(p.name for p in root.iterdir()) == sorted([made[0].name, made[4].name, "keep-me"])
    assert prune(root, 10_000) == []


@pytest.mark.slow(26)
@pytest.mark.timeout(150)
def test_sigterm_mid_flight_holds_and_writes_the_flight_folder(tmp_path):
    flights = tmp_path / "flights"
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim, side=40.0)).accepted
        cfg = tmp_path / "companion.toml"
        cfg.write_text(f"connect = '{sim.url('onboard')}'\narm = true\nallocator = 'tvp'\n"
                       f"[log]\ndirectory = '{flights}'\nmax_mb = 100\n")
        rc, _, rest = signal_mid_flight(["run", "--config", str(cfg)], signal.SIGTERM)
        n = len(sim.setpoints)
        assert sim.wait_for(lambda s: s.mode == "AUTO.LOITER", timeout=3), sim.mode   # hold was requested
        time.sleep(0.5)
        assert len(sim.setpoints) == n  # nothing streamed after the exit
    assert rc == 1, rest
    assert "SIGTERM: stopping the stream and requesting hold" in rest and "hold requested" in rest
    (folder,) = flight_dirs(flights)
    summary = (folder / "summary.txt").read_text()
    assert "interrupted (SIGTERM)" in summary and "waypoints reached" in summary
    from companion.logs.tlog_reader import read_tlog
    log = read_tlog(folder / "flight.tlog")
    assert log.setpoints is not None and len(log.setpoints) > 100
    assert any(m.mode == "OFFBOARD" for m in log.modes)
    page = folder / "report.html"
    text = page.read_text()
    assert "interrupted (SIGTERM)" in text and 'id="waypoints"' in text
    # the run's page in the browser: no console error, its rows and plots there, not blank
    need_chromium()
    got = open_page(page, tmp_path / "shot.png")
    assert [m for level, m in got["console"] if level == "SEVERE"] == []
    # the take-off point and the square's two waypoints (all planned; the app had passed none at 10 %)
    assert got["rows"]["waypoints"] == 3 and got["rows"]["events"] >= 1 and got["fetched"] == []
    assert got["topview_traces"] >= 6 and got["timeplot_traces"] >= 8
    assert blank_fraction(got["pixels"]) < 0.9


@pytest.mark.timeout(150)
def test_run_report_writes_the_flight_page_from_its_tlog(tmp_path, capsys):
    """`companion run --report DIR`: a whole flight; the page's closest approaches, measured again from
    the tlog's LOCAL_POSITION_NED, agree with the app's own (measured by its streamer in flight)."""
    out = tmp_path / "report"
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim)).accepted
        rc = main(["run", "--connect", sim.url("onboard"), "--arm", "--report", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert {p.name for p in out.iterdir()} >= {"flight.tlog", "report.html", "summary.txt"}
    summary = (out / "summary.txt").read_text()
    app_closest = {int(line.split()[1].rstrip(":")): float(line.split()[3])
                   for line in summary.splitlines() if line.lstrip().startswith("item ")}
    assert len(app_closest) >= 2
    page = (out / "report.html").read_text()
    assert "completed" in page and "No plan" not in page and "No tlog" not in page
    rows = {r[0]: r for r in _rows(page)}
    assert set(rows) == {str(s) for s in app_closest}
    for seq, d in app_closest.items():
        r = rows[str(seq)]
        assert abs(float(r[3].split()[0]) - d) < 0.6, (r, d)   # the page's (from the tlog) vs the app's own
        assert r[5] != "-" and r[6] == "yes"                    # reached, and when


def _rows(page: str) -> list[list[str]]:
    import re
    table = page.split('id="waypoints"')[1].split("</table>")[0]
    return [re.findall(r"<td>(.*?)</td>", r) for r in re.findall(r"<tr>(.*?)</tr>", table)[1:]]


def test_no_mission_still_writes_the_summary_and_a_page_that_says_so(tmp_path):
    out = tmp_path / "report"
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        rc = main(["run", "--connect", sim.url("onboard"), "--mission-wait", "1", "--report", str(out)])
    assert rc == 1
    assert "no flyable mission within 1 s" in (out / "summary.txt").read_text()
    page = (out / "report.html").read_text()
    assert "No plan: the flight ended before a mission was planned." in page and "No waypoints" in page
