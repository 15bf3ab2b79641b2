"""The board's status words read by the host's fail-closed policy: what each bit of the wire's
status, fault and input words means for the HAL (:class:`~ecp_rt.hal.board.Status`), the words
that contradict each other, and the names of bits and codes for messages. Pure logic, no I/O; the
serial and CAN drivers share it (docs/protocol.md 1.1 and 4.1)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag
from typing import Any

from ecp_rt import protocol as p
from ecp_rt.hal.board import Status

__all__ = ["BoardWords", "bit_names", "code_name", "fault_names", "map_status"]

_ST, _FL = p.Status, p.Fault
_FAULT_MAP = (
    (int(_FL.WATCHDOG), int(Status.WATCHDOG_TRIPPED)),
    (int(_FL.ESTOP), int(Status.ESTOP)),
    (int(_FL.ENC_JUMP | _FL.ENC_RANGE), int(Status.ENCODER_FAULT)),
    (int(_FL.AMP_FAULT | _FL.LSW_WIRING), int(Status.BOARD_FAULT)),
)
_INPUT_MAP = (  # inputs that stop a run even before the board latches their fault
    (int(p.Input.ESTOP), int(Status.ESTOP)),
    (int(p.Input.AMP_FAULT), int(Status.BOARD_FAULT)),
)
_STATUS_MAP = (
    (int(_ST.ENABLED), int(Status.ENABLED)),
    (int(_ST.AT_SWITCH), int(Status.LIMIT_SWITCH)),
    (int(_ST.PAST_TRAVEL), int(Status.TRAVEL_LIMIT)),
    (int(_ST.CLAMPED), int(Status.FORCE_CLAMPED)),
)


@dataclass(frozen=True)
class BoardWords:
    """The board's own words of one sample, raw, as far as the link carries them.

    ``narrow``: a CAN sample, whose ``status`` is the low byte of the board's and whose ``faults``
    is the low byte joined with the bits above it from the latest FAULT frame; ``inputs`` is None
    there (not on the CAN link).
    """

    status: int
    faults: int
    inputs: int | None = None
    narrow: bool = False

    def as_dict(self) -> dict[str, Any]:
        """The words and their names, for the run log's ``fault`` event."""
        return {
            "status": self.status,
            "status_bits": bit_names(p.Status, self.status),
            "faults": self.faults,
            "fault_bits": bit_names(p.Fault, self.faults),
            "inputs": self.inputs,
            "input_bits": None if self.inputs is None else bit_names(p.Input, self.inputs),
            "narrow": self.narrow,
        }


def bit_names(flags: type[IntFlag], word: int) -> str:
    """``"ENABLED|SESSION"`` for a word of ``flags``; undefined bits as ``bit12``; ``"none"`` for
    0."""
    names = [f.name for f in flags if word & f and f.name]
    known = sum(int(f) for f in flags)
    names += [f"bit{i}" for i in range(16) if word & ~known & (1 << i)]
    return "|".join(names) if names else "none"


def map_status(words: BoardWords) -> tuple[int, str | None]:
    """The :class:`ecp_rt.hal.board.Status` bits of a sample, and what in the board's words the host
    cannot accept.

    The fail-closed rule (docs/protocol.md 4): disabling faults map to the HAL's fault bits
    (watchdog, e-stop, encoder, board); AT_SWITCH and PAST_TRAVEL become LIMIT_SWITCH and
    TRAVEL_LIMIT, the warnings (LIMIT_HIT, TRAVEL_HIT, TICK_LATE) nothing. Anything else the host
    cannot interpret (an undefined bit, status.FAULT without a disabling fault it knows, words that
    contradict each other, a board without our session or configuration) is returned as the second
    item, and the caller adds :attr:`~ecp_rt.hal.board.Status.PROTOCOL_FAULT`: it stops the run.
    """
    out = 0
    for board_bit, hal_bit in _STATUS_MAP:
        if words.status & board_bit:
            out |= hal_bit
    for board_bits, hal_bit in _FAULT_MAP:
        if words.faults & board_bits:
            out |= hal_bit
    for input_bits, hal_bit in _INPUT_MAP:
        if (words.inputs or 0) & input_bits:
            out |= hal_bit
    problems = _contradictions(words)
    return out, "; ".join(problems) if problems else None


def _contradictions(words: BoardWords) -> list[str]:
    st, fl, inp = words.status, words.faults, words.inputs
    S, F = p.Status, p.Fault
    visible_st = 0xFF if words.narrow else 0xFFFF
    problems = []
    for name, word, known in (
        ("status", st, p.STATUS_KNOWN),
        ("faults", fl, p.FAULT_KNOWN),
        ("inputs", inp or 0, p.INPUT_KNOWN),
    ):
        if word & ~known:
            problems.append(f"undefined {name} bits {word & ~known:#06x}")
    disabling = fl & p.DISABLING_FAULTS
    if st & S.FAULT and not disabling:
        where = " (on CAN the bits above 7 come only with the FAULT frame)" if words.narrow else ""
        problems.append(
            f"status.FAULT without a disabling fault the host knows (faults {fl:#06x}){where}"
        )
    if disabling & (0xFF if words.narrow else 0xFFFF) and not st & S.FAULT:
        problems.append(f"disabling fault {bit_names(F, disabling)} without status.FAULT")
    if not st & S.SESSION:
        problems.append(
            "the board reports no session with this host (reset, or a HELLO from elsewhere)"
        )
    if st & S.ENABLE_REFUSED:
        problems.append("the board refuses to enable the amplifier (status.ENABLE_REFUSED)")
    if st & S.LIMIT_BLOCK and not st & (S.AT_SWITCH | S.PAST_TRAVEL):
        problems.append("status.LIMIT_BLOCK without a limit switch or travel limit reached")
    if st & (S.CLAMPED | S.LIMIT_BLOCK) and not st & S.ENABLED:
        problems.append("status.CLAMPED / LIMIT_BLOCK while the amplifier is disabled")
    if visible_st & S.WARNING:
        if bool(st & S.WARNING) != bool(fl & p.WARNING_FAULTS):
            problems.append(
                f"status.WARNING {'set' if st & S.WARNING else 'clear'} but warning faults "
                f"{fl & p.WARNING_FAULTS:#06x}"
            )
        if not st & S.CONFIGURED:
            problems.append(
                "the board runs on its defaults, not the host's CONFIG (status.CONFIGURED clear: "
                "reset?)"
            )
    if inp is not None:
        switches = inp & (p.Input.LSW1_NEG | p.Input.LSW1_POS | p.Input.LSW2_NEG | p.Input.LSW2_POS)
        if bool(switches) != bool(st & S.AT_SWITCH):
            problems.append(
                f"limit-switch inputs {switches:#04x} but status.AT_SWITCH "
                f"{'set' if st & S.AT_SWITCH else 'clear'}"
            )
        if inp & p.Input.AMP_FAULT and not fl & F.AMP_FAULT:
            problems.append("amplifier-fault input active without the AMP_FAULT fault")
        if inp & p.Input.ESTOP and not fl & F.ESTOP:
            problems.append("e-stop input active without the ESTOP fault")
    return problems


def fault_names(faults: int) -> str:
    """``"WATCHDOG|ESTOP"`` for a board fault word (undefined bits as ``bit12``), ``"none"`` when
    0."""
    return bit_names(p.Fault, faults)


def code_name(code: int) -> str:
    """The name of an ACK/NACK code, also for a code this protocol does not define."""
    try:
        return p.AckCode(code).name
    except ValueError:
        return f"undefined code {code}"
