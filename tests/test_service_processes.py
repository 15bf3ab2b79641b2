"""`ecp-rt serve` in two processes: the rings between them (records, fail closed), and each
process ended by a signal or killed outright while an experiment runs: the run ends safely (zero
force, amplifier disabled: the loop's own shutdown, or the board's watchdog), its log stays
readable, and the service either ends or shows the fault until `clear` starts a new real-time
process."""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import signal
import time
from pathlib import Path

import pytest
from hil_support import RELAXED, Rig

from ecp_rt.hal.board import Status
from ecp_rt.log.reader import LogReader, open_log
from ecp_rt.runtime.commands import MoveReference, SetReference
from ecp_rt.runtime.ring import Ring, RingError
from ecp_rt.runtime.ring_log import RingEvent
from ecp_rt.runtime.sample import Sample, pack_record
from ecp_rt.service.rt_link import (
    COMMAND,
    COMMAND_SCHEMA,
    REPORT,
    REPORT_SCHEMA,
    CommandReader,
    CommandSender,
    Message,
    ReportReader,
    ReportSender,
)
from tests.test_service import ctl, request, start_serve, stop_serve, wait_for_state


def _sample(seq: int) -> Sample:
    nan = math.nan
    return Sample(
        0.001 * seq, 0.001 * seq, seq, (seq, -seq), (1e-3, 2e-3), (nan, 0.03), (0.1,) * 5,
        0.5, 0.4, 0.1, 0.5, 0.5, 12.0, 0x3,
    )  # fmt: skip


# ---- the rings -----------------------------------------------------------------------------------


def test_commands_and_reports_cross_the_rings_in_order() -> None:
    with (
        Ring.create(1 << 16, schema=COMMAND_SCHEMA) as commands,
        Ring.create(1 << 16, schema=REPORT_SCHEMA) as reports,
    ):
        sender, reader = CommandSender(commands), CommandReader(commands)
        change = MoveReference(0.004, 0.2)
        assert sender.send("stop", source="a test")
        assert sender.send("change", kind="setpoint", detail={"setpoint.qdo": 0.034}, change=change)
        assert reader.poll() == [
            Message("stop", {"source": "a test"}),
            Message("change", {"kind": "setpoint", "detail": {"setpoint.qdo": 0.034},
                               "change": change}),
        ]  # fmt: skip
        assert reader.poll() == [] and sender.reader_age_s < 1.0  # the poll is a sign of life
        with pytest.raises(ValueError, match="unknown command"):
            sender.send("launch")

        out, back = ReportSender(reports, clock=lambda: 1.5), ReportReader(reports)
        out.sample(_sample(7))
        out.event("setpoint", {"setpoint.qdo": 0.034})
        assert out.report("state", {"state": "running", "fault": None})
        got = back.read()
        assert isinstance(got[0], Sample) and pack_record(got[0]) == pack_record(_sample(7))
        assert got[1] == RingEvent(1.5, "setpoint", {"setpoint.qdo": 0.034})
        assert got[2] == Message("state", {"state": "running", "fault": None})
        with pytest.raises(ValueError, match="unknown report"):
            out.report("gossip", {})


def test_a_full_report_ring_drops_and_counts_it_never_blocks_the_loop() -> None:
    with Ring.create(512, schema=REPORT_SCHEMA) as reports:
        out, back = ReportSender(reports, clock=time.monotonic), ReportReader(reports)
        for seq in range(10):  # 178 bytes each with the record's header: two fit
            out.sample(_sample(seq))
        # timeout 0, the loop's way: no waiting for room (156 bytes left)
        assert not out.report("snapshot", {"counts": list(range(100, 200))})
        assert back.drops() == {"samples": 8, "events": 0, "reports": 1}
        assert [s.seq for s in back.read()] == [0, 1]


@pytest.mark.parametrize(
    ("kind", "payload", "message"),
    [
        (COMMAND, pickle.dumps(("launch", {})), "command 'launch' is not one this code knows"),
        (COMMAND, pickle.dumps(("stop", ["not", "a", "dict"])), "is not one this code knows"),
        (COMMAND, b"\x80\x05garbage", "malformed command record"),
        (REPORT, b"", "command ring record of kind 6"),
    ],
)
def test_a_command_this_code_does_not_write_is_refused(
    kind: int, payload: bytes, message: str
) -> None:
    with Ring.create(4096, schema=COMMAND_SCHEMA) as commands:
        commands.append(kind, payload)
        with pytest.raises(RingError, match=message):
            CommandReader(commands).poll()


def test_a_report_this_code_does_not_write_is_refused() -> None:
    with Ring.create(4096, schema=REPORT_SCHEMA) as reports:
        reports.append(REPORT, pickle.dumps(("ready", "no dict")))
        with pytest.raises(RingError, match="report 'ready' is not one this code knows"):
            ReportReader(reports).read()
        reports.append(9, b"")
        with pytest.raises(RingError, match="report ring record of kind 9"):
            ReportReader(reports).read()


def test_a_ring_of_the_other_direction_is_not_attached() -> None:
    with Ring.create(4096, schema=COMMAND_SCHEMA) as commands:
        with pytest.raises(RingError, match="holds records of schema"):
            Ring.attach(commands.name, schema=REPORT_SCHEMA)


def test_changes_are_values_that_cross_processes() -> None:
    change = SetReference({"kind": "sine", "amplitude_m": 0.005, "freq_hz": 0.5, "cycles": 1})
    assert pickle.loads(pickle.dumps(change)) == change


# ---- the processes -------------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _nice_of_threads(pid: int) -> list[int]:
    """The niceness of each thread of ``pid`` (field 19 of /proc/PID/task/TID/stat)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(FileNotFoundError):
            out.append(int((task / "stat").read_text().rsplit(")", 1)[1].split()[16]))
    return out


def _gone(pid: int, timeout_s: float = 30.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            return True
        if state == "Z":  # exited, not yet reaped by its (gone) parent's successor
            return True
        time.sleep(0.05)
    return False


def _ended_by_sigterm(log_path: str) -> LogReader:
    """The log, checked: the run ended by SIGTERM, the amplifier disabled without a problem."""
    log = open_log(log_path)
    events = {e.kind: e.detail for e in log.events()}
    assert events["shutdown"]["kind"] == "signal" and events["shutdown"]["signal"] == 15
    assert events["disable"]["problems"] == []
    return log


def _running(sock: Path) -> dict:
    assert ctl(sock, "start", "--duration", "60")[0] == 0
    status = wait_for_state(sock, "running")
    time.sleep(1.0)
    return status


@pytest.mark.slow
def test_the_loop_runs_in_a_process_of_its_own(tmp_path: Path) -> None:
    sock, _, proc = start_serve(tmp_path)
    try:
        status = request(sock, "status")["result"]
        loop_pid = status["loop_pid"]
        assert loop_pid != proc.pid and loop_pid in _children(proc.pid)
        assert status["state"] == "idle" and len(status["q_m"]) == 2
        # the loop's process holds no socket: the control socket is the service's alone
        fds = [os.readlink(f) for f in Path(f"/proc/{loop_pid}/fd").iterdir() if f.exists()]
        assert not [f for f in fds if f.startswith("socket:")], fds
        # the service's I/O threads step back for the loop's process (nice 10); the loop's: 0
        assert set(_nice_of_threads(loop_pid)) == {0}
        assert 10 in _nice_of_threads(proc.pid), _nice_of_threads(proc.pid)
    finally:
        assert stop_serve(proc) == 0


@pytest.mark.slow
def test_sigkill_of_the_service_ends_the_experiment_safely(tmp_path: Path) -> None:
    """The kernel tells the real-time process (PR_SET_PDEATHSIG): it ends the experiment as on
    SIGTERM, closes its log and the board, and exits."""
    sock, _, proc = start_serve(tmp_path)
    try:
        status = _running(sock)
        loop_pid, log_path = status["loop_pid"], status["log_path"]
        proc.kill()
        proc.wait(10)
        assert _gone(loop_pid), "the real-time process outlived the service"
    finally:
        stop_serve(proc)
    log = _ended_by_sigterm(log_path)
    final = list(log.samples())[-1]
    assert not final.status & Status.ENABLED and final.tau_n == 0.0  # disabled, zero force


@pytest.mark.slow
def test_sigterm_of_the_service_ends_the_experiment_safely_then_both_processes(
    tmp_path: Path,
) -> None:
    sock, _, proc = start_serve(tmp_path)
    try:
        status = _running(sock)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert _gone(status["loop_pid"])
    finally:
        stop_serve(proc)
    assert not _ended_by_sigterm(status["log_path"]).truncated


@pytest.mark.slow
def test_sigterm_of_the_real_time_process_ends_the_experiment_and_latches_a_fault(
    tmp_path: Path,
) -> None:
    sock, _, proc = start_serve(tmp_path)
    try:
        status = _running(sock)
        os.kill(status["loop_pid"], signal.SIGTERM)
        status = wait_for_state(sock, "fault")
        assert "ended unasked (exit code 0)" in status["fault"]
        last = status["last_result"]
        assert last["stop_kind"] == "signal" and last["board_disabled"] is True
        assert last["log_dropped"] == 0
        events = {e.kind: e.detail for e in open_log(last["log_path"]).events()}
        assert events["shutdown"]["signal"] == 15
        # refused until clear; clear starts a new real-time process, which runs the next one
        code, reply = ctl(sock, "start")
        assert code == 2 and reply["error"]["code"] == "wrong_state"
        assert ctl(sock, "clear")[0] == 0
        idle = wait_for_state(sock, "idle", 60)
        assert idle["loop_pid"] != status["loop_pid"]
        assert ctl(sock, "start", "--duration", "1")[0] == 0
        code, reply = ctl(sock, "wait", "--timeout", "60")
        assert reply["result"]["last_result"]["stop_kind"] == "duration"
    finally:
        assert stop_serve(proc) == 0


@pytest.mark.hardware_like
def test_sigkill_of_the_real_time_process_leaves_the_board_watchdog_to_disable(
    tmp_path: Path,
) -> None:
    """Over the serial link to the virtual rig: the real-time process killed outright mid-run;
    the board's watchdog disables the amplifier, its log is readable to its last chunk (the
    writer finishes it), the service shows the fault, and `clear` brings a new real-time process
    that opens the board again."""
    rig_cfg = tmp_path / "rig.toml"
    rig_cfg.write_text(RELAXED)
    with Rig("--transport", "serial", "--config", str(rig_cfg)) as rig:
        sock, _, proc = start_serve(tmp_path, "--backend", "serial", "--port", rig.path,
                                    config=RELAXED)  # fmt: skip
        try:
            status = _running(sock)
            rig.wait_for("enable", 10)
            writers = _children(status["loop_pid"])
            os.kill(status["loop_pid"], signal.SIGKILL)
            trip = rig.wait_for("watchdog_trip", 10)
            assert trip["force_n"] == 0.0 and trip["amp_enabled"] is False
            status = wait_for_state(sock, "fault")
            assert f"exit code {-signal.SIGKILL}" in status["fault"]
            assert all(_gone(w) for w in writers)
            samples = list(open_log(status["log_path"]).samples())
            seqs = [s.seq for s in samples]
            assert len(seqs) >= 500 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            assert ctl(sock, "clear")[0] == 0
            wait_for_state(sock, "idle", 60)
            assert ctl(sock, "start", "--duration", "1")[0] == 0
            reply = ctl(sock, "wait", "--timeout", "60")[1]
            last = reply["result"]["last_result"]
            assert last["stop_kind"] == "duration" and last["board_disabled"] is True
        finally:
            assert stop_serve(proc) == 0


@pytest.mark.slow
def test_an_estop_kills_a_real_time_process_that_hangs(tmp_path: Path) -> None:
    sock, _, proc = start_serve(tmp_path)
    try:
        status = _running(sock)
        loop_pid = status["loop_pid"]
        os.kill(loop_pid, signal.SIGSTOP)  # hung: it reads no commands
        time.sleep(1.5)
        assert ctl(sock, "estop")[0] == 0
        status = wait_for_state(sock, "fault")
        assert "was killed" in status["fault"] and _gone(loop_pid)
        time.sleep(0.5)  # the service has seen it gone: the first reason stays
        assert "was killed" in request(sock, "status")["result"]["fault"]
        assert ctl(sock, "clear")[0] == 0
        assert wait_for_state(sock, "idle", 60)["loop_pid"] != loop_pid
    finally:
        assert stop_serve(proc) == 0
