"""The long-running ecp-rt service: its state machine, loop and local control interface."""
