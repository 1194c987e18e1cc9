"""Values as plain JSON: one conversion for recordings (the recording writer) and ``--json`` output.

Kept free of numpy, typer and the recording stack, so importing it costs nothing at start-up.
"""

from __future__ import annotations

import math
from typing import Any


def jsonable(value: Any) -> Any:
    """numpy scalars/arrays (anything with ``tolist``) to plain Python, recursively through
    dicts, lists and tuples (keys as str); non-finite floats to None (JSON null)."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
