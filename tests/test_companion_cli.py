"""`companion run`: exit codes, one-sentence errors, a full flight with a .tlog."""
import subprocess
import sys

import pytest

from companion.cli import main
from companion.sim import SimAutopilot

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from signal_flight import signal_mid_flight  # noqa: E402
from test_companion_app import square, upload  # noqa: E402


def test_bad_connection_string_is_one_sentence_and_exit_1(capsys):
    assert main(["run", "--connect", "serial-port-42"]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "cannot use connection string 'serial-port-42'" in out[0]


def test_bad_rate_is_refused(capsys):
    assert main(["run", "--connect", "udpin:0.0.0.0:14540", "--rate", "0.5"]) == 2
    assert "--rate" in capsys.readouterr().err


def test_missing_signing_key_file_is_reported(capsys, tmp_path):
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        rc = main(["run", "--connect", sim.url("onboard"), "--signing-key", str(tmp_path / "nokey")])
    assert rc == 1 and "cannot read the signing key file" in capsys.readouterr().out


@pytest.mark.timeout(120)
def test_run_flies_and_writes_a_tlog_pymavlink_reads(capsys, tmp_path):
    log = tmp_path / "flight.tlog"
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim)).accepted
        rc = main(["run", "--connect", sim.url("onboard"), "--arm", "--allocator", "tvp", "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0, out
    for line in ("connected to PX4 sysid 1", "mission 4 items", "planned", "offboard engaged", "done (rtl)"):
        assert line in out
    code = ("import sys; from pymavlink import mavutil; m=mavutil.mavlink_connection(sys.argv[1]); n={}\n"
            "while True:\n x=m.recv_match()\n if x is None: break\n k=(x.get_type(), x.get_srcComponent()); n[k]=n.get(k,0)+1\n"
            "print(n.get(('SET_POSITION_TARGET_LOCAL_NED',191),0), n.get(('LOCAL_POSITION_NED',1),0), n.get(('HEARTBEAT',191),0))")
    res = subprocess.run([sys.executable, "-c", code, str(log)], capture_output=True, text=True, timeout=60)
    sp, pos, hb = map(int, res.stdout.split())
    assert sp > 500 and pos > 200 and hb >= 5


@pytest.mark.timeout(120)
def test_ctrl_c_stops_streaming_and_requests_hold():
    import signal
    import time
    with SimAutopilot("px4", ekf_settle_s=0) as sim:
        assert upload(sim, square(sim, side=40.0)).accepted
        rc, _, rest = signal_mid_flight(["run", "--connect", sim.url("onboard"), "--arm", "--allocator", "tvp"],
                                        signal.SIGINT)
        n = len(sim.setpoints)
        assert sim.wait_for(lambda s: s.mode == "AUTO.LOITER", timeout=10), (sim.mode, sim.events_of("mode")[-4:], rest[-800:])
        time.sleep(0.5)
        assert len(sim.setpoints) == n  # nothing streamed after the exit
    assert rc == 1
    assert "Ctrl-C" in rest and "hold requested" in rest
