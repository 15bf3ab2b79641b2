"""Packaged data: the default rig configuration (``default_rig.toml``)."""
