"""Run `companion run ...` in a child process, send it a signal once it flies, and collect its output:
the Ctrl-C test (SIGINT) and the service's SIGTERM test share it."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time


def signal_mid_flight(argv: list[str], sig: int, *, when: str = "10%", timeout_s: float = 60.0):
    """(return code, output before the signal, output after it). The signal goes when a status line
    contains `when` (the plan's progress); the flight must have engaged offboard by then."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # SIGINT's default disposition in the child, as from a terminal: a shell that runs the suite in
    # the background (CI) starts it with SIGINT ignored, and Python then installs no Ctrl-C handler
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    out = []
    try:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            line = proc.stdout.readline()
            out.append(line)
            if when in line or (not line and proc.poll() is not None):
                break
        assert any("offboard engaged" in line for line in out), "".join(out)
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, "".join(out), rest
