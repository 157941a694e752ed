"""How strict each check is at the evaluator's margin: one table, read by the checks (:mod:`.checks`,
:class:`.geometry.SceneGeometry`) and by the prompts that tell a model the same rules.

Lengths are in units of the target's axis length L (Eq. 4), the unit the prompts speak in, with a
floor in metres for tiny objects; shares are of a reference's footprint (its half-size from its
centre) or of the distance between two references.
"""

from __future__ import annotations

from typing import Any, Mapping

SIDE_OVERLAP_L, SIDE_OVERLAP_MIN_M = 0.1, 0.003
"""left of / right of / in front of / behind: the footprints may overlap along that direction by at most
this much (also the interpenetration allowed between any two objects)."""

REST_L, REST_MIN_M = 0.15, 0.004
"""Resting on a surface (and "on top of"): the bottom within this much of the surface, above or below."""

ON_FOOTPRINT = 0.9
"""on top of: the target's centre within this share of the reference's half-size from its centre."""

INSIDE_FOOTPRINT, INSIDE_BELOW_TOP = 0.75, 0.1
"""inside: the centre within this share of the reference's half-size, and the bottom at or above the
reference's base and below its top by at least this share of its height."""

BETWEEN_FROM, BETWEEN_TO, BETWEEN_OFF_LINE = 0.25, 0.75, 0.25
"""between A and B: the centre from this share to that share of the way from A to B, and off the line
A-B by at most this share of their distance."""

CENTER_L = 1.5
"""in the center of: within this many units of the middle (or a quarter of the objects' spread, if more)."""


def tolerance_m(units: float, floor_m: float, axis_length_m: float) -> float:
    """A tolerance of ``units`` axis lengths, at least ``floor_m`` metres."""
    return max(floor_m, units * axis_length_m)


def _share(x: float) -> str:
    return f"{x:.0%}"


def _units(units: float, floor_m: float, axis_length_m: float | None) -> str:
    """A tolerance in axis units for this target (its metre floor counted), as a prompt states it."""
    if not axis_length_m:
        return f"{units:g}"
    return f"{tolerance_m(units, floor_m, axis_length_m) / axis_length_m:.2g}"


def rule_fields(refs: tuple[str, ...], target: str, axis_length_m: float | None) -> Mapping[str, Any]:
    """The fields a relation's rule line is filled with: the objects, and this table's limits in words
    (lengths in axis units of ``target``, whose axis length is ``axis_length_m`` metres)."""
    return {
        "target": target,
        "ref": refs[0] if refs else "other objects",
        "ref2": refs[1] if len(refs) > 1 else "",
        "refs": ", ".join(f"the {r}" for r in refs) if refs else "the other objects",
        "overlap": _units(SIDE_OVERLAP_L, SIDE_OVERLAP_MIN_M, axis_length_m),
        "rest": _units(REST_L, REST_MIN_M, axis_length_m),
        "on_share": _share(ON_FOOTPRINT),
        "inside_share": _share(INSIDE_FOOTPRINT),
        "below_top": _share(INSIDE_BELOW_TOP),
        "between_from": _share(BETWEEN_FROM),
        "between_to": _share(BETWEEN_TO),
        "off_line": _share(BETWEEN_OFF_LINE),
        "center": f"{CENTER_L:g}",
    }


RULE_FIELDS: tuple[str, ...] = tuple(rule_fields(("a",), "b", None))
"""Every field a rule line may use."""
