"""The hardware abstraction layer: the board interface and units beside its backends (sim,
serial, CAN over python-can, SLCAN) and the board tools (status, zero)."""
