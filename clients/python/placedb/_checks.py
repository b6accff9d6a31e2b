"""The two checks every conversion uses: an INVALID_ARGUMENT naming the field, and a
choice from a table of names."""

from __future__ import annotations

from typing import Any, Mapping

from ._errors import Error


def _bad(field_name: str, message: str) -> Error:
    return Error("INVALID_ARGUMENT", f"{field_name}: {message}")


def _choice(table: Mapping[Any, int], value: Any, field_name: str) -> Any:
    key = value.lower() if isinstance(value, str) else value
    if key not in table:
        names = ", ".join(repr(k) for k in table if k is not None)
        raise _bad(field_name, f"is {value!r}; expected one of {names}")
    return table[key]
