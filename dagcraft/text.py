"""Text from outside made valid UTF-8: the one helper every boundary uses.

Python's ``str`` may hold what UTF-8 cannot encode: a lone UTF-16 surrogate (U+D800..U+DFFF).
``json.loads`` makes one of a ``"\\udcff"`` escape (any Ollama or OpenAI-compatible server may
send it), PyYAML of a ``"\\udcff"`` escape in a double-quoted scalar, ``sys.argv`` of a byte
that is not UTF-8. Protobuf refuses such a ``str`` in a ``string`` field (``UnicodeEncodeError``)
and so does the MCAP writer, so it must not get past the place where it entered.

- :func:`clean_text`: any ``str`` (or ``bytes``, decoded as UTF-8) as text that encodes to
  UTF-8; what cannot be encoded is replaced, never raised.
- :func:`clean_tree`: the same for every string (keys too) of a parsed YAML/JSON document.
- :func:`lossless_bytes` / :func:`from_lossless_bytes`: the original, surrogates included, as
  bytes and back (the query log keeps a raw reply that needed cleaning this way).

Plain Python: no protobuf, nothing of a role (the contracts floor).
"""

from __future__ import annotations

import re
from typing import Any

REPLACEMENT = "\ufffd"
_SURROGATE = re.compile("[\ud800-\udfff]")


def clean_text(s: Any) -> str:
    """``s`` as a ``str`` that encodes to UTF-8, never raising.

    - ``str``: a high surrogate followed by a low one (two code points, as UTF-16 has them) is
      joined into the character they encode; every other (lone) surrogate becomes U+FFFD.
      Anything else is kept as is. The common case (no surrogate) is one regex search, and
      returns ``s`` itself.
    - ``bytes`` / ``bytearray``: decoded as UTF-8, each invalid sequence U+FFFD.
    - ``None``: ``""``; anything else: ``str(s)``, cleaned.

    NUL (U+0000) and the other control characters are kept: they are valid UTF-8, protobuf
    ``string`` fields and MCAP carry them, and the recording keeps what was said. A consumer
    that cannot show them (a terminal, HTML) escapes them itself; the YAML loader refuses them
    in a file's text (not in a ``"\\0"`` escape), as YAML does.
    """
    if isinstance(s, bytes | bytearray):
        return bytes(s).decode("utf-8", "replace")
    if s is None:
        return ""
    if not isinstance(s, str):
        s = str(s)
    if _SURROGATE.search(s) is None:
        return s
    # UTF-16 joins well-formed pairs; the decoder's "replace" turns each lone half into U+FFFD
    return s.encode("utf-16-le", "surrogatepass").decode("utf-16-le", "replace")


def is_clean(s: str) -> bool:
    """Whether ``s`` encodes to UTF-8 as it is (no surrogate)."""
    return _SURROGATE.search(s) is None


def clean_tree(value: Any) -> Any:
    """``value`` with every ``str`` in it cleaned (:func:`clean_text`), dict keys included;
    dicts and lists are rebuilt only where something changed (the common case returns
    ``value`` itself). For parsed YAML/JSON documents (dicts, lists, scalars)."""
    if isinstance(value, str):
        return clean_text(value)
    if isinstance(value, dict):
        out = {clean_tree(k): clean_tree(v) for k, v in value.items()}
        changed = len(out) != len(value) or any(
            a is not b or out[a] is not v for a, (b, v) in zip(out, value.items(), strict=True)
        )
        return out if changed else value
    if isinstance(value, list):
        items = [clean_tree(v) for v in value]
        return items if any(a is not b for a, b in zip(items, value, strict=True)) else value
    return value


def lossless_bytes(s: str) -> bytes:
    """``s`` as UTF-8 bytes, lone surrogates included (encoded as their 3-byte form, which
    strict UTF-8 forbids): :func:`from_lossless_bytes` gives ``s`` back exactly."""
    return s.encode("utf-8", "surrogatepass")


def from_lossless_bytes(b: bytes) -> str:
    """The ``str`` of :func:`lossless_bytes`. Bytes that are not even that (a foreign sender)
    come back with each undecodable byte as a ``surrogateescape`` code point, so nothing is
    lost and nothing raises."""
    try:
        return bytes(b).decode("utf-8", "surrogatepass")
    except UnicodeDecodeError:
        return bytes(b).decode("utf-8", "surrogateescape")
