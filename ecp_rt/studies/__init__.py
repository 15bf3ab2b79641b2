"""The paper's experiments and figures in simulation: scenarios, tracking, PID tuning, the report,
plots."""
