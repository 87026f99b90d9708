"""Parsing JSON that comes from outside (uploads, request bodies, artifact files)."""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

#: Deepest nesting accepted. Our own documents nest a few levels (an artifact about 6); what is stored
#: must also be served back, and the response encoder refuses depths Python's parser still takes (~1000).
MAX_DEPTH = 64

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


def loads(raw: str | bytes | bytearray) -> Any:
    """``json.loads`` for untrusted text: nesting deeper than :data:`MAX_DEPTH` is refused as a
    ``json.JSONDecodeError`` ("nested too deeply") like any other malformed document, rather than
    stored unservable or, past the parser's recursion limit, escaping as a ``RecursionError``."""
    doc = raw if isinstance(raw, str) else ""
    try:
        value = json.loads(raw)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", doc, 0) from None
    if isinstance(value, dict | list) and _max_depth(raw) > MAX_DEPTH:
        raise json.JSONDecodeError(f"nested too deeply (more than {MAX_DEPTH} levels)", doc, 0)
    return value


def _max_depth(raw: str | bytes | bytearray) -> int:
    """Deepest bracket nesting of a valid JSON text (strings blanked first), vectorised: a walk over
    the parsed values would cost more than the parse for a large upload."""
    data = raw.encode() if isinstance(raw, str) else bytes(raw)
    codes = np.frombuffer(_STRING.sub(b'""', data), dtype=np.uint8)
    step = np.zeros(codes.size, dtype=np.int32)
    step[(codes == ord("[")) | (codes == ord("{"))] = 1
    step[(codes == ord("]")) | (codes == ord("}"))] = -1
    return int(np.cumsum(step).max(initial=0))


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """Command-line ``OPTION=VALUE`` items as a dict; each value is read as JSON where it parses
    (``2``, ``true``, ``[0.1, 0.2]``) and kept as the plain string otherwise (``submovement``).

    Raises ValueError naming the item that has no ``=`` or no option name.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"takes OPTION=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out
