"""Strict JSON for every layer: values with NaN and infinities as null (the socket's replies, the
live view's messages, the command line's ``--json``, the virtual rig's events)."""

from __future__ import annotations

import math
from typing import Any


def jsonable(obj: Any) -> Any:
    """A copy of ``obj`` with NaN and infinities as null (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj
