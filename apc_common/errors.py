"""One way to say what is wrong with validated input (config, model files, scenarios, requests), and
the cap on free text that can echo outside input."""

from __future__ import annotations

from pydantic import ValidationError


def describe(err: ValidationError) -> str:
    """'field.sub[0]: what is wrong; …' without pydantic's prefixes. A model-level check whose
    message already starts with the field it is about is kept as it is."""
    parts = []
    for e in err.errors():
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in e["loc"]).lstrip(".")
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(msg if not loc or msg.startswith(loc) else f"{loc}: {msg}")
    return "; ".join(parts)


# Longest free text (a reason, an echoed request) kept in an event or a reply.
MAX_TEXT = 300


def clip(text: str, limit: int = MAX_TEXT) -> str:
    """`text` cut to `limit` characters, saying how much was cut."""
    if len(text) <= limit:
        return text
    return f"{text[:limit]}… ({len(text) - limit} more characters)"



def printable(value: object) -> str:
    """`value` as one line of text that cannot drive a terminal: every character that is not printable
    (newlines, ESC and the other control characters, format characters such as U+200B or a bidirectional
    override) shown as its Python escape (`\\n`, `\\x1b`, `\\u200b`). Whatever came over the wire goes
    through this before it is printed."""
    text = str(value)
    if text.isprintable():
        return text
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)
