"""A real ground station: MAVProxy (from PyPI) drives the SITL process over loopback UDP."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from aquashield.core.mavlink import free_udp_port

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")


class Output:
    """Collects a process's output as it comes (prompts end without a newline)."""

    def __init__(self, proc: subprocess.Popen):
        self.text = ""
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc) -> None:
        while chunk := os.read(proc.stdout.fileno(), 4096):
            with self._lock:
                self.text += chunk.decode(errors="replace")

    def wait_for(self, needle: str, timeout: float = 30.0, after: int = 0) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                i = self.text.find(needle, after)
            if i >= 0:
                return i + len(needle)
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy never printed {needle!r} in {timeout} s; it printed:\n{self.text[-3000:]}")


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install MAVProxy, in the dev extra)")
def test_mavproxy_sees_a_rover_boat_and_its_mode_and_arm_commands_act(tmp_path):
    port = free_udp_port()
    status = tmp_path / "status.json"
    sitl = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--mavlink", f"udpout:127.0.0.1:{port}",
                             "--duration", "120", "--status-every", "0.5", "--status-file", str(status),
                             "--tlog", str(tmp_path / "sitl.tlog")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)
    gcs = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--source-system=255",
                            f"--logfile={tmp_path / 'mavproxy.tlog'}", f"--state-basedir={tmp_path}"],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
    out = Output(gcs)

    def command(line: str) -> None:
        gcs.stdin.write((line + "\n").encode())
        gcs.stdin.flush()

    try:
        at = out.wait_for("online system 1", timeout=60)
        at = out.wait_for("Mode MANUAL", after=at)  # MAVProxy decoded the Rover mode of a surface boat
        at = out.wait_for("Received 18 parameters", timeout=60, after=at)
        command("status GLOBAL_POSITION_INT")
        at = out.wait_for("GLOBAL_POSITION_INT {", after=at)
        assert "lat : 4543" in out.text[at:at + 200]  # the scenario's origin, Lake Garda
        command("mode HOLD")
        at = out.wait_for("DO_SET_MODE: ACCEPTED", after=at)
        at = out.wait_for("HOLD>", after=at)
        command("arm throttle")
        at = out.wait_for("COMPONENT_ARM_DISARM: ACCEPTED", after=at)
        out.wait_for("ARMED", after=at)
        end = time.monotonic() + 10
        while time.monotonic() < end:
            s = json.loads(status.read_text()) if status.exists() else {}
            if s.get("mode") == "HOLD" and s.get("armed"):
                break
            time.sleep(0.2)
        assert s["mode"] == "HOLD" and s["armed"], s
        link = s["link"]
        assert link["bad_crc"] == link["bad_data"] == link["truncated"] == link["unauthorised"] == 0, link
        command("exit")
        gcs.stdin.close()
        gcs.wait(timeout=20)
    finally:
        for p in (gcs, sitl):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    assert sitl.returncode in (0, -15), sitl.stderr.read().decode()
