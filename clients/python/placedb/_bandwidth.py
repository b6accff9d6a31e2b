"""A map's bandwidth budget (``MapSchema.budget``, docs/budget.md): the value and its
conversion to and from the ``placedb.v1.BandwidthBudget`` message. Kept apart from
``_budget`` (the session) so that ``_convert`` can read it back without a cycle."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Dict, Mapping

from ._checks import _bad
from ._closures import uint_of
from ._proto import placedb_pb2 as pb

__all__ = ["BandwidthBudget", "budget_in", "budget_out"]


@dataclass(frozen=True)
class BandwidthBudget:
    """How much a map verifies and asks of its robots' uplinks (see ``create_map`` and
    docs/budget.md). Every ``period_s`` seconds (default 1.0) the server picks up to
    ``verifications_per_period`` candidate pairs per robot with candidates (default 5)
    and asks the robots for the deferred local features those pairs need, at most
    ``uplink_bytes_per_s × period_s`` bytes per robot per period (0: no limit). Zero
    fields take the server's defaults."""

    verifications_per_period: int = 0
    period_s: float = 0.0
    uplink_bytes_per_s: int = 0


_FIELDS = tuple(f.name for f in fields(BandwidthBudget))


def budget_in(value: Any, field_name: str) -> pb.BandwidthBudget:
    """A ``placedb.v1.BandwidthBudget`` from a :class:`BandwidthBudget`, a mapping of its
    fields, or the message itself."""
    if isinstance(value, pb.BandwidthBudget):
        return value
    if isinstance(value, BandwidthBudget):
        given: Dict[str, Any] = {name: getattr(value, name) for name in _FIELDS}
    elif isinstance(value, Mapping):
        given = dict(value)
        unknown = sorted(set(given) - set(_FIELDS))
        if unknown:
            raise _bad(field_name, f"unknown field(s) {', '.join(unknown)}; expected {', '.join(_FIELDS)}")
    else:
        raise _bad(field_name, f"expected placedb.BandwidthBudget or a dict of its fields, got {type(value).__name__}")
    period = given.get("period_s") or 0.0
    try:
        period = float(period)
    except (TypeError, ValueError):
        raise _bad(f"{field_name}.period_s", f"is {period!r}; expected seconds (0: the server's default)") from None
    if not math.isfinite(period) or period < 0:
        raise _bad(f"{field_name}.period_s", f"is {period!r}; expected a non-negative number of seconds")
    return pb.BandwidthBudget(
        verifications_per_period=uint_of(
            given.get("verifications_per_period") or 0, f"{field_name}.verifications_per_period", 32
        ),
        period_s=period,
        uplink_bytes_per_s=uint_of(given.get("uplink_bytes_per_s") or 0, f"{field_name}.uplink_bytes_per_s"),
    )


def budget_out(b: pb.BandwidthBudget) -> BandwidthBudget:
    return BandwidthBudget(
        verifications_per_period=b.verifications_per_period,
        period_s=b.period_s,
        uplink_bytes_per_s=b.uplink_bytes_per_s,
    )
