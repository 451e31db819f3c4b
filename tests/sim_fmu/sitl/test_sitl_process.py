"""``aquashield sitl`` as a process: arguments, refusals, clean shutdown on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from aquashield.cli import main
from aquashield.core.mavlink import free_udp_port
from tests.processes import wait_until_serving


@pytest.mark.parametrize("argv, message", [
    (["--speed", "fast"], "speed='fast'"),
    (["--param", "BOGUS=1"], "unknown parameter 'BOGUS'"),
    (["--param", "WP_RADIUS=-1"], "WP_RADIUS = -1.0 is outside"),
    (["--loss", "1.5"], "packet_loss = 1.5"),
    (["--mavlink", "nonsense:foo"], "nonsense:foo"),
    (["--scenario", "varied"], "draws a new obstacle layout every episode"),
])
def test_bad_arguments_exit_2_with_a_message(argv, message, capsys, tmp_path):
    assert main(["sitl", "--duration", "1", "--tlog", str(tmp_path / "x.tlog"), *argv]) == 2
    assert message in capsys.readouterr().err


def test_window_argument_is_checked(capsys):
    with pytest.raises(SystemExit):
        main(["sitl", "--gps-dropout", "5:2"])
    assert "START < END" in capsys.readouterr().err


def test_sigterm_stops_cleanly_with_a_final_status(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "s.tlog"
    p = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--mavlink", f"udpout:127.0.0.1:{port}",
                          "--tlog", str(tlog), "--status-every", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the tlog fills from the main loop, which runs after the handlers are installed
    wait_until_serving(p, lambda: tlog.exists() and tlog.stat().st_size > 0, "telemetry in the tlog")
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "(final)" in out and "mode=MANUAL" in out
    assert tlog.stat().st_size > 0


def test_docs_list_every_parameter():
    from pathlib import Path

    from aquashield.sim_fmu.sitl.params import PARAMS

    text = (Path(__file__).resolve().parents[3] / "docs" / "sitl.md").read_text()
    missing = [p.name for p in PARAMS if p.name not in text]
    assert not missing, f"docs/sitl.md does not document {missing}"
