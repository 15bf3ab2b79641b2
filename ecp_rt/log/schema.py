"""Each run-log channel's schema and encoding in one place: the sample record as one CDR message
of the ROS 2 message type :data:`SAMPLE_MSGDEF` (which Foxglove decodes natively), written by
:mod:`ecp_rt.log.writer` and read back by :mod:`ecp_rt.log.reader` with :func:`unpack_sample`."""

from __future__ import annotations

import struct

from ecp_rt.hal.board import Status
from ecp_rt.runtime.sample import Sample

__all__ = [
    "CDR_LE_HEADER",
    "SAMPLE_MSGDEF",
    "SAMPLE_SCHEMA_NAME",
    "SAMPLE_STRUCT",
    "pack_sample",
    "unpack_sample",
]

SAMPLE_SCHEMA_NAME = "ecp_rt/msg/Sample"

SAMPLE_MSGDEF = """\
# One control-loop tick of ecp-rt (ECP Model 210, two carts). SI units unless stated.
float64 t_host_s      # host monotonic time [s]
float64 t_board_s     # board sample clock [s]
uint32 seq            # board sequence number
int32[2] counts       # encoder counts of cart 1 and cart 2
float64[2] q_m        # measured positions of cart 1 and cart 2 [m]
float64[2] r_m        # set points of cart 1 and cart 2 at this tick [m] (NaN: none)
float64[2] e_m        # measured errors q_m - r_m of cart 1 and cart 2 [m]
float64[5] xi         # filter state x1..x5 [m, m/s, m s, m, m/s]
float64 tau_d_n       # regulator force tau_d [N]
float64 u_n           # attenuator force u [N]
float64 tau_cmd_n     # commanded force tau_d + u [N]
float64 tau_n         # saturated force sent to the board [N]
float32 lateness_us   # lateness of the tick against its deadline [us]
float32 compute_us    # compute time of the tick [us]
uint32 status         # board status bits, named below
"""
SAMPLE_MSGDEF += "".join(f"uint32 STATUS_{bit.name}={int(bit)}\n" for bit in Status)

# CDR little-endian: 4-byte encapsulation header, then the fields aligned to their own size
# relative to the end of the header (4 pad bytes after counts align q_m to 8). 164-byte payload.
CDR_LE_HEADER = b"\x00\x01\x00\x00"
SAMPLE_STRUCT = struct.Struct("<4sddI2i4x2d2d2d5d4d2fI")
# Logs of ecp-rt 0.x before the set points were logged: no r_m, e_m (read with r_m = NaN).
SAMPLE_STRUCT_V1 = struct.Struct("<4sddI2i4x2d5d4d2fI")

_U32 = 0xFFFFFFFF
_NO_SETPOINT = (float("nan"), float("nan"))


def pack_sample(s: Sample) -> bytes:
    """Encode a sample as one CDR (little-endian) message of the ``ecp_rt/msg/Sample`` schema."""
    c, q, r, x = s.counts, s.q_m, s.r_m, s.xi
    return SAMPLE_STRUCT.pack(
        CDR_LE_HEADER,
        s.t_host_s,
        s.t_board_s,
        s.seq & _U32,
        c[0],
        c[1],
        q[0],
        q[1],
        r[0],
        r[1],
        q[0] - r[0],
        q[1] - r[1],
        x[0],
        x[1],
        x[2],
        x[3],
        x[4],
        s.tau_d_n,
        s.u_n,
        s.tau_cmd_n,
        s.tau_n,
        s.lateness_us,
        s.compute_us,
        s.status & _U32,
    )


def unpack_sample(data: bytes) -> Sample:
    """Decode one ``ecp_rt/msg/Sample`` CDR message (the inverse of :func:`pack_sample`); a
    message of the older layout without set points reads with ``r_m`` NaN."""
    if data[:2] == CDR_LE_HEADER[:2]:
        if len(data) == SAMPLE_STRUCT.size:
            v = SAMPLE_STRUCT.unpack(data)
            return Sample(v[1], v[2], v[3], v[4:6], v[6:8], v[8:10], v[12:17], *v[17:])
        if len(data) == SAMPLE_STRUCT_V1.size:
            v = SAMPLE_STRUCT_V1.unpack(data)
            return Sample(v[1], v[2], v[3], v[4:6], v[6:8], _NO_SETPOINT, v[8:13], *v[13:])
    raise ValueError(f"not an ecp_rt/msg/Sample CDR little-endian message ({len(data)} bytes)")
