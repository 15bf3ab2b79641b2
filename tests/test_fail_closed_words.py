"""Property: the daemon's loop runs on only the board words the spec documents as good, and stops
within one sample on any other, whatever status, fault and input words a board sends (Hypothesis).

The board is tests/spec_board.py on its thread-less ``port`` link (deterministic: every read ticks
it), the host the real serial driver and control loop with the H-infinity controller. The oracle
below is written from docs/protocol.md section 4.1, not from the driver's code.
"""

from __future__ import annotations

from unittest.mock import patch

from hypothesis import given, settings
from hypothesis import strategies as st
from spec_board import Script, SpecBoard, SpecPort
from test_loop import ListLogger

from ecp_rt import protocol as p
from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.hal import serial as sb
from ecp_rt.hal.clock import MonotonicClock
from ecp_rt.runtime.loop import ControlLoop, LoopSettings
from ecp_rt.runtime.stop import SAFETY_STOPS, StopKind

S = p.Status
CFG = load_config().with_overrides({"loop": {"max_consecutive_overruns": 10**9}}, "test")
CONTROLLER = make_controller("hinf", CFG)
RUNNING = int(S.ENABLED | S.SESSION | S.CONFIGURED)
TICKS_AFTER = 20  # control ticks a good run goes on after the words change


def documented_good(status: int, faults: int, inputs: int) -> bool:
    """docs/protocol.md 4.1: a running board's words on which the host may go on applying force."""
    # (ints, not IntFlags: ~ of an IntFlag keeps only its defined bits and would hide the
    # undefined ones)
    return (
        status & ~int(S.CLAMPED | S.WARNING)
        == RUNNING  # enabled, in our session and configuration, nothing else
        and faults & ~int(p.WARNING_FAULTS) == 0  # warnings only ...
        and bool(status & S.WARNING) == bool(faults)  # ... and shown by status.WARNING
        and inputs == 0  # no switch, amplifier fault or e-stop input
    )


_good = st.builds(
    lambda clamped, warn: (
        RUNNING | (S.CLAMPED if clamped else 0) | (S.WARNING if warn else 0),
        warn,
        0,
    ),
    st.booleans(),
    st.sampled_from([0, *map(int, p.WARNING_FAULTS), int(p.WARNING_FAULTS)]),
)
_arbitrary = st.tuples(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF), st.integers(0, 0xFF))


def _flip(words: tuple[int, int, int], bit: int) -> tuple[int, int, int]:
    w = list(words)
    w[bit // 16] ^= 1 << (bit % 16) if bit < 32 else 1 << (bit - 32)
    return int(w[0]), int(w[1]), int(w[2]) & 0xFF


_near_good = st.builds(_flip, _good, st.integers(0, 39))  # one bit away from a good state
WORDS = st.one_of(_good, _near_good, _arbitrary)


@settings(max_examples=200, deadline=None)
@given(words=WORDS, after=st.integers(1, 40))
def test_runs_only_on_documented_good_words(words: tuple[int, int, int], after: int) -> None:
    status, faults, inputs = words
    spec = SpecBoard("port", Script(after=after, status=status, faults=faults, inputs=inputs))
    CONTROLLER.reset()
    log = ListLogger()
    with patch.object(sb.serial, "serial_for_url", lambda url, **kw: SpecPort(spec)):
        board = sb.create_board(CFG, "spec-port")
        board.open()
        try:
            settings_ = LoopSettings.from_config(CFG, (after + TICKS_AFTER) / CFG.rate_hz)
            # type: ignore[arg-type]
            r = ControlLoop(board, CONTROLLER, settings_, clock=MonotonicClock(), logger=log).run()
        finally:
            board.close()
    assert spec.errors == [] and spec.fault_sample is not None
    if documented_good(status, faults, inputs):
        assert r.stop.kind is StopKind.DURATION, (r.stop, words)
        assert r.control_ticks == after + TICKS_AFTER
        return
    assert r.stop.kind in SAFETY_STOPS and r.stop.kind is not StopKind.OVERRUN, (r.stop, words)
    # it stopped on the first sample with those words
    assert r.control_ticks == after, (
        r.control_ticks,
        words,
    )
    assert spec.enabled_force_after_fault() == []
    assert spec.applied[-1][1:] == (False, 0)  # and left the board disabled, zero force
    assert [e for e, _ in log.events].count("fault") == 1
