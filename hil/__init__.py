"""ecp-rt hardware-in-the-loop tools: the simulated rig behind the real firmware core.

:mod:`hil.fwcore` binds the interface board's C firmware core (``firmware_bridge/core``, built
as ``firmware_bridge/build/libecpfw.so``) with ctypes, so that a host simulation drives exactly
the code that runs on the board: protocol decoding, watchdog, force and travel limits.
"""
