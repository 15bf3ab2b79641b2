"""`ecp-rt serve` over the serial link to the virtual rig (`ecp-hil serve`): experiments through
the firmware and its link; a board lost mid-experiment (the rig's output stalls past the link
timeout) ends the experiment safely, the service stays up, `clear` opens the board again and the
next experiment works."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from hil_support import RELAXED, Rig

from ecp_rt.config import load_config
from ecp_rt.log.reader import open_log
from tests.test_service import ctl, start_serve, stop_serve, wait_for_state

TIMEOUTS = RELAXED.replace("link_timeout_s = 0.25", "link_timeout_s = 0.1")


@pytest.mark.hardware_like
def test_board_loss_mid_experiment_leaves_the_service_up(tmp_path: Path) -> None:
    with Rig("--transport", "serial", "--config", str(_rig_config(tmp_path))) as rig:
        sock, _, proc = start_serve(tmp_path, "--backend", "serial", "--port", rig.path,
                                    config=TIMEOUTS)  # fmt: skip
        try:
            code, reply = ctl(sock, "start", "--duration", "30")
            assert code == 0
            wait_for_state(sock, "running")
            rig.wait_for("enable", 10)
            time.sleep(0.5)
            rig.send("stall 600")  # the board's output stops for 0.6 s: the link is lost
            status = wait_for_state(sock, "fault")
            last = status["last_result"]
            assert last["stop_kind"] == "link" and "link lost" in last["stop_reason"]
            assert "safety stop" in status["fault"]
            rig.wait_for("stall_end", 5)
            code, reply = ctl(sock, "start")
            assert code == 2 and reply["error"]["code"] == "wrong_state"
            code, reply = ctl(sock, "clear")  # opens the board again
            assert code == 0
            wait_for_state(sock, "idle")
            code, reply = ctl(sock, "start", "--duration", "30")
            assert code == 0
            wait_for_state(sock, "running")
            time.sleep(1.0)
            new = load_config(None).qdo + 0.004  # the set point moved online, over the link
            assert ctl(sock, "set", f"setpoint.qdo={new}")[0] == 0
            time.sleep(2.0)
            assert ctl(sock, "stop")[0] == 0
            code, reply = ctl(sock, "wait", "--timeout", "30")
            second = reply["result"]["last_result"]
            assert second["stop_kind"] == "request" and second["board_disabled"] is True
            assert reply["result"]["state"] == "idle" and second["log_dropped"] == 0
            log = open_log(second["log_path"])
            assert [e.detail["setpoint.qdo"] for e in log.events() if e.kind == "setpoint"] == [
                pytest.approx(new)
            ]
            driven = [s for s in log.samples() if not math.isnan(s.r_m[1])]
            assert driven[-1].r_m[1] == pytest.approx(new)
            assert abs(driven[-1].q_m[1] - new) < 1e-3  # cart 2 went there
            assert rig.named("disable")[-1]["force_n"] == 0.0
            # an e-stop reaches the board (it latches it) and latches the service's fault
            code, reply = ctl(sock, "start", "--duration", "30", "--reference",
                              "step:size_m=0.005,dwell_s=0.5,reps=3")  # fmt: skip
            assert code == 0
            wait_for_state(sock, "running")
            time.sleep(0.5)
            code, reply = ctl(sock, "estop")
            status = wait_for_state(sock, "fault")
            assert "e-stop" in status["fault"]
            rig.wait_for("estop", 5)
            code, reply = ctl(sock, "clear")
            wait_for_state(sock, "idle")
        finally:
            assert stop_serve(proc) == 0


def _rig_config(tmp_path: Path) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(TIMEOUTS)
    return path
