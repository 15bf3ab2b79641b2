"""ecp-rt: real-time discontinuous H-infinity controller for the ECP Model 210 rectilinear plant."""

__version__ = "0.1.0"
