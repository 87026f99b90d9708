"""Parsing JSON that comes from outside (uploads, request bodies, artifact files)."""

from __future__ import annotations

import json
from typing import Any


def loads(raw: str | bytes | bytearray) -> Any:
    """``json.loads`` for untrusted text: nesting deeper than Python's parser recurses is refused as a
    ``json.JSONDecodeError`` ("nested too deeply") like any other malformed document, not a
    ``RecursionError`` that escapes every caller's error handling."""
    try:
        return json.loads(raw)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", raw if isinstance(raw, str) else "", 0) from None
