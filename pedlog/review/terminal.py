"""Strings from a log made safe for a terminal: what could move the cursor, recolour, reorder or hide text is escaped.

A log's topics, frame ids, encodings and schema names are whatever its recorder wrote. Printed raw, a newline forges a
row of `pedlog info`'s table, an ANSI escape (ESC [ ...) recolours or rewrites the screen, and a bidi override
(U+202E) shows text in another order than it is stored. `printable()` writes each such character as a visible escape
(`\\n`, `\\x1b`, `\\u202e`), the way Python's repr() does, and leaves every other character as it is.

The escape is idempotent (its output holds only characters it keeps), so a message escaped where it is built can be
escaped again where it is printed. Backslashes are therefore kept as they are: `\\n` in the output is either an
escaped newline or a backslash and an n in the log, which a reader who needs the exact bytes gets from `--json`.
"""

from __future__ import annotations

import unicodedata

# Escaped: C0 controls and DEL (Cc, newline and tab included), C1 controls (Cc), format characters (Cf: the bidi
# embeddings, overrides and isolates U+202A-U+202E and U+2066-U+2069, the marks U+200E / U+200F / U+061C, zero-width
# U+200B-U+200D, U+FEFF, the tag characters U+E0000-U+E007F that can smuggle hidden text), lone surrogates (Cs,
# which json.loads accepts and which would fail to encode on stdout) and the line / paragraph separators U+2028 /
# U+2029 (Zl, Zp) that some terminals and str.splitlines() treat as newlines.
_ESCAPED_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})
_SHORT = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def escape_char(ch: str) -> str:
    """Return one character's visible escape: \\n, \\r, \\t, \\xHH below U+0100, \\uHHHH, or \\UHHHHHHHH."""
    if ch in _SHORT:
        return _SHORT[ch]
    code = ord(ch)
    if code < 0x100:
        return f"\\x{code:02x}"
    if code < 0x10000:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"


def needs_escape(ch: str) -> bool:
    """Say whether a character is escaped by printable() (a control, format, surrogate or line-separator character)."""
    return unicodedata.category(ch) in _ESCAPED_CATEGORIES


def printable(text: object) -> str:
    """Return str(text) with every control, format (bidi included) and line-breaking character visibly escaped."""
    s = str(text)
    # The common case, checked in C: isprintable() is False for every escaped category (and for a few it keeps).
    if s.isprintable():
        return s
    return "".join(escape_char(ch) if needs_escape(ch) else ch for ch in s)


__all__ = ["escape_char", "needs_escape", "printable"]
