"""The H-infinity design: the backlash and friction laws, the linear design model, the
Riccati solvers, gamma_min and the gains."""
