"""Identifying a rig: experiments the daemon runs, and the fit of the plant to their logs."""
