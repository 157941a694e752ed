"""Instruction parser: a rearrangement instruction in plain English -> a structured :class:`Goal`.

The heuristic agent plays every loop role from this goal, and the benchmark writes its
task instructions in the vocabulary below so they parse. Everything is lower-cased;
object names come from the scene (``mug``, ``mug_2``, ``red_mug``) and match as written,
with underscores read as spaces, plurals (``mugs``), the bare stem when it is unique
(``mug`` for ``mug_2``), the last word when unique (``mug`` for ``red_mug``), and a few
synonyms (``cup`` -> ``teacup``, ``pot``/``kettle`` -> ``teapot``, ``pen`` -> ``marker``).
Colour and other adjectives between the article and the name are skipped.

Relations (the reference objects follow the phrase):
- ``left of`` / ``to the left of`` / ``on the left (side) of``; the same for ``right``
- ``in front of``; ``behind`` / ``in back of`` / ``at the back of``
- ``on top of`` / ``on`` / ``onto`` / ``atop`` / ``above``
- ``inside`` / ``into`` / ``in`` (a container such as a bowl or a mug)
- ``between X and Y``
- ``in the center (centre, middle) of`` X, Y and Z, of the table, or of ``all``/``the other
  objects`` (no names: the centre of every other movable object)
- ``pour ... into X`` (the spout over X and pointing toward it)
``on the table`` next to another relation only names the support and is dropped.

Orientations:
- ``upright`` / ``standing`` / ``right side up`` / ``vertical``
- ``upside down`` / ``inverted`` / ``flipped``
- ``lying flat`` / ``lying down`` / ``on its side`` / ``sideways`` / ``horizontal``
- ``<part> facing|pointing|points|faces|aimed <direction>``, also ``the <part> of the mug
  facing right``, ``the mug's <part> pointing up``, ``with its <part> to the left``;
  direction = left/right/front/forward/back/backward/up/down, ``the viewer``/``the camera``
  (front), or an object (``spout toward the cup``). ``<part>`` is a semantic axis name of
  the target (``handle``, ``spout``, ``cap``, ``up``, ...); ``the mug facing right`` uses the
  target's first axis other than ``up``.

The Open6DOR phrasing parses as is: "Place the mug to the left of the plate on the table.
We also need to specify the rotation: the handle of the mug facing right."
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Literal, Mapping, Sequence

from vlmpose_core.errors import VlmposeError

RelationKind = Literal["left", "right", "front", "back", "on", "inside", "between", "center", "pour"]
OrientationKind = Literal["upright", "upside_down", "lying", "facing"]

RELATION_PHRASES: dict[str, str] = {
    "left": "left of",
    "right": "right of",
    "front": "in front of",
    "back": "behind",
    "on": "on top of",
    "inside": "inside",
    "between": "between",
    "center": "in the center of",
    "pour": "pour into",
}
ORIENTATION_PHRASES: dict[str, str] = {
    "upright": "upright",
    "upside_down": "upside down",
    "lying": "lying flat",
    "facing": "facing",
}

_SYNONYMS = {
    "cup": ("teacup",),
    "pot": ("teapot",),
    "kettle": ("teapot",),
    "pen": ("marker",),
    "flask": ("bottle",),
    "dish": ("plate",),
    "container": ("box",),
}
_VERBS = (
    r"(?:place|put|move|set|position|rotate|turn|flip|lay|stand|pour|pick|push|slide|shift|bring|"
    r"arrange|orient|tilt|drop|insert|get|keep|leave|make|have|spin|twist|relocate)"
)
_FILL = r"(?:(?:the|a|an|this|that|its)\s+)?(?:[a-z]+\s+){0,2}?"
_OBJ = r"#(\d+)#"
_DIRS = (
    r"(?P<dir>left|right|front|forwards?|back|backwards?|up|upwards?|down|downwards?|the\s+viewer|the\s+camera|"
    r"the\s+front|the\s+back|the\s+left|the\s+right|the\s+top|the\s+bottom|away\s+from\s+the\s+(?:viewer|camera)|"
    r"(?:the\s+)?(?:[a-z]+\s+){0,2}?#\d+#)"
)
_FACE = r"(?:facing|faces|face|pointing|points|point|pointed|aimed|aiming|aims|aim|oriented|turned|directed)"
_PART_WORD = r"(?P<part>[a-z]+|#\d+#)"


class InstructionError(VlmposeError):
    """An instruction the rule-based parser cannot turn into a goal (says what was missing)."""


@dataclass(frozen=True)
class Relation:
    """Where the target goes relative to ``refs`` (object names; empty ``refs`` for
    ``center`` means the centre of every other movable object)."""

    kind: RelationKind
    refs: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.kind == "between":
            return f"between {' and '.join(self.refs)}"
        if self.kind == "center":
            return f"in the center of {', '.join(self.refs) if self.refs else 'the other objects'}"
        return f"{RELATION_PHRASES[self.kind]} {', '.join(self.refs)}"


@dataclass(frozen=True)
class Orientation:
    """How the target is turned.

    ``facing``: the semantic axis ``part`` (None = the target's main non-up axis) points
    along the direction word ``direction`` (a WorldFrame word) or toward object ``toward``.
    """

    kind: OrientationKind
    part: str | None = None
    direction: str | None = None
    toward: str | None = None

    def describe(self) -> str:
        if self.kind != "facing":
            return ORIENTATION_PHRASES[self.kind]
        where = self.direction if self.direction else f"toward {self.toward}"
        return f"{self.part or 'front'} facing {where}"


@dataclass(frozen=True)
class Goal:
    """The parsed instruction: which object moves, where it goes and how it is turned."""

    text: str
    target: str
    relations: tuple[Relation, ...] = ()
    orientations: tuple[Orientation, ...] = ()

    @property
    def related(self) -> tuple[str, ...]:
        """Reference objects in order of mention (relations first, then facing-toward objects)."""
        out: list[str] = []
        for rel in self.relations:
            out += [r for r in rel.refs if r not in out]
        out += [o.toward for o in self.orientations if o.toward and o.toward not in out]
        return tuple(out)

    def describe(self) -> str:
        parts = [r.describe() for r in self.relations] + [o.describe() for o in self.orientations]
        return f"{self.target}: " + "; ".join(parts)


def name_aliases(names: Sequence[str]) -> dict[str, str]:
    """Lower-case phrases -> object name, for every name in ``names`` (ambiguous phrases dropped)."""
    exact: dict[str, str] = {}
    loose: dict[str, set[str]] = {}

    def forms(phrase: str) -> list[str]:
        return [phrase, phrase + "s", phrase + "es"]

    for name in names:
        low = name.lower()
        for phrase in {low, low.replace("_", " ")}:
            for f in forms(phrase):
                exact.setdefault(f, name)
        spaced = re.sub(r"[_\s]+", " ", low).strip()
        stem = re.sub(r"\s*\d+$", "", spaced)
        words = stem.split()
        extra = {stem} | ({words[-1]} if words else set())
        for word, targets in _SYNONYMS.items():
            if stem in targets or (words and words[-1] in targets):
                extra.add(word)
        for phrase in extra:
            if phrase:
                for f in forms(phrase):
                    loose.setdefault(f, set()).add(name)
    out = dict(exact)
    for phrase, owners in loose.items():
        if phrase not in out and len(owners) == 1:
            out[phrase] = next(iter(owners))
    return out


def _mask_objects(text: str, aliases: Mapping[str, str]) -> tuple[str, list[str]]:
    """Replace each object mention with ``#k#``; returns the masked text and names by k."""
    if not aliases:
        return text, []
    pattern = "|".join(re.escape(a) for a in sorted(aliases, key=len, reverse=True))
    found: list[str] = []

    def sub(m: re.Match) -> str:
        found.append(aliases[m.group(0)])
        return f" #{len(found) - 1}# "

    masked = re.sub(rf"(?<![\w#])(?:{pattern})(?![\w#])", sub, text)
    masked = re.sub(r"#(\d+)# 's\b|#(\d+)# ’s\b", lambda m: f"#{m.group(1) or m.group(2)}# ", masked)
    return re.sub(r"[ \t]+", " ", masked), found


def parse_instruction(
    text: str,
    names: Sequence[str],
    *,
    scenery: Iterable[str] = (),
    parts: Mapping[str, Iterable[str]] | None = None,
    target: str | None = None,
) -> Goal:
    """Parse ``text`` against the scene's object names.

    names : movable object names (candidates for the target and the references).
    scenery : names of supports such as ``table`` (may be references, never the target).
    parts : object name -> its semantic axis names; used to resolve ``<part> facing ...``.
    target : the target when already known (a user override or the selection result).
    Raises :class:`InstructionError` when no object or no relation/orientation is found.
    """
    if not isinstance(text, str) or not text.strip():
        raise InstructionError(
            "cannot interpret the instruction: it is empty; say which object goes where, "
            "e.g. 'place the mug to the left of the plate'"
        )
    movable = list(names)
    scenery = [s for s in scenery if s not in movable]
    aliases = name_aliases(movable + scenery)
    low = " " + re.sub(r"\s+", " ", text.lower().replace("-", " ")) + " "
    masked, mentions = _mask_objects(low, aliases)
    if not any(m in movable for m in mentions) and target is None:
        raise InstructionError(
            f"cannot interpret the instruction: it names none of the scene's objects ({', '.join(movable) or 'none'})"
        )
    work = [masked]  # mutable holder: matched phrases are blanked so they are not read twice

    def take(pattern: str) -> list[re.Match]:
        matches = list(re.finditer(pattern, work[0]))
        s = work[0]
        for m in reversed(matches):
            s = s[: m.start()] + " " * (m.end() - m.start()) + s[m.end() :]
        work[0] = s
        return matches

    def obj(k: str) -> str:
        return mentions[int(k)]

    orientations: list[Orientation] = []
    relations: list[Relation] = []
    # orientations whose words would otherwise read as relations ("on its side")
    if take(r"\bupside down\b|\binverted\b|\bflipped( over)?\b|\bturned over\b"):
        orientations.append(Orientation("upside_down"))
    if take(
        r"\b(?:lying|lie|laid|lay(?:ing)?)(?: down)?(?: flat)?(?: on its side)?\b|\bon (?:its|their) side\b|"
        r"\bsideways\b|\bhorizontal(?:ly)?\b|\bflat\b"
    ):
        orientations.append(Orientation("lying"))
    facing = _facing(take, obj, [p for ps in (parts or {}).values() for p in ps])
    if take(r"\bupright\b|\bstanding(?: up)?\b|\bstand(?:s)? up\b|\bright side up\b|\bvertical(?:ly)?\b|\berect\b"):
        orientations.append(Orientation("upright"))
    orientations += facing

    pour = bool(re.search(r"\bpour", low))
    for m in take(rf"\bbetween\s+{_FILL}{_OBJ}\s*,?\s*(?:and|&)\s+{_FILL}{_OBJ}"):
        relations.append(Relation("between", (obj(m.group(1)), obj(m.group(2)))))
    for m in take(
        rf"\b(?:in|at|to|into|near)?\s*(?:the\s+)?(?:very\s+)?(?:center|centre|middle)\b"
        rf"(?:\s+of\s+(?:(?:all|every|each|the|other|remaining|rest|of)\s+)*"
        rf"(?:(?P<objs>{_FILL}{_OBJ}(?:\s*,\s*(?:and\s+)?{_FILL}{_OBJ}|\s+and\s+{_FILL}{_OBJ})*)|"
        rf"objects|items|things|them|scene|everything|others))?"
    ):
        refs = tuple(obj(k) for k in re.findall(_OBJ, m.group("objs") or ""))
        relations.append(Relation("center", refs))
    side: dict[str, RelationKind] = {"left": "left", "right": "right"}
    for word, kind in side.items():
        for m in take(rf"\b(?:to|on|at|towards?)?\s*(?:the\s+)?{word}(?:\s+hand)?(?:\s+side)?\s+of\s+{_FILL}{_OBJ}"):
            relations.append(Relation(kind, (obj(m.group(1)),)))
    for m in take(rf"\bin\s+front\s+of\s+{_FILL}{_OBJ}|\bbefore\s+{_FILL}{_OBJ}"):
        relations.append(Relation("front", (obj(m.group(1) or m.group(2)),)))
    for m in take(rf"\b(?:behind|in\s+back\s+of|at\s+the\s+back\s+of|to\s+the\s+back\s+of)\s+{_FILL}{_OBJ}"):
        relations.append(Relation("back", (obj(m.group(1)),)))
    for m in take(rf"\b(?:inside(?:\s+of)?|into|in|within)\s+{_FILL}{_OBJ}"):
        relations.append(Relation("pour" if pour else "inside", (obj(m.group(1)),)))
    for m in take(rf"\b(?:on\s+top\s+of|onto|on\s+to|on|atop|above|over|upon)\s+{_FILL}{_OBJ}"):
        relations.append(Relation("pour" if pour else "on", (obj(m.group(1)),)))

    chosen = target if target is not None else _pick_target(work[0], mentions, movable, relations, orientations)
    if chosen is None:
        raise InstructionError(
            "cannot interpret the instruction: no object to move was found among "
            f"{', '.join(movable)}; name it, e.g. 'place the {movable[0] if movable else 'mug'} ...'"
        )
    relations = [
        Relation(r.kind, tuple(x for x in r.refs if x != chosen)) if r.kind == "center" else r
        for r in relations
        if chosen not in r.refs or r.kind == "center"
    ]
    if any(r.kind != "on" or r.refs[0] not in scenery for r in relations):
        relations = [r for r in relations if not (r.kind == "on" and r.refs[0] in scenery)]
    orientations = [o for o in orientations if o.toward != chosen]
    orientations = [_resolve_part(o, chosen, parts) for o in orientations]
    if not relations and not orientations:
        missing = _unknown_reference(work[0])
        if missing is not None:
            raise InstructionError(
                f"cannot interpret the instruction: it names '{missing}', which is not in the "
                f"scene; the scene's objects are: {', '.join(movable + scenery) or 'none'}"
            )
        raise InstructionError(
            "cannot interpret the instruction: found no relation (left of, right of, in front of, behind, on top of, "
            "inside, between, in the center of, pour into) or orientation (upright, upside down, lying flat, "
            "<part> facing <direction>) in it"
        )
    return Goal(
        text=text,
        target=chosen,
        relations=tuple(dict.fromkeys(relations)),
        orientations=tuple(dict.fromkeys(orientations)),
    )


_STOP = {
    "it",
    "they",
    "which",
    "so",
    "and",
    "that",
    "then",
    "object",
    "to",
    "also",
    "now",
    "will",
    "must",
    "should",
    "is",
    "be",
    "one",
    "all",
    "them",
    "with",
    "its",
    "their",
    "the",
}
_DIR_WORDS = {
    "left": "left",
    "right": "right",
    "front": "front",
    "forward": "front",
    "forwards": "front",
    "back": "back",
    "backward": "back",
    "backwards": "back",
    "up": "up",
    "upward": "up",
    "upwards": "up",
    "down": "down",
    "downward": "down",
    "downwards": "down",
    "viewer": "front",
    "camera": "front",
    "top": "up",
    "bottom": "down",
}
_COMMON_PARTS = ("handle", "spout", "cap", "tip", "opening", "mouth", "lid", "nozzle", "head", "blade", "front", "up")


_RELATION_WORDS = (
    r"(?:(?:to|on|at)\s+the\s+)?(?:left|right)(?:\s+hand)?(?:\s+side)?\s+of|in\s+front\s+of|"
    r"in\s+back\s+of|at\s+the\s+back\s+of|behind|on\s+top\s+of|onto|atop|above|inside(?:\s+of)?|"
    r"into|between|next\s+to|beside|near|on|in"
)
_ARTICLE = r"(?:(?:the|a|an|this|that)\s+)?"


def _unknown_reference(masked: str) -> str | None:
    """The phrase after a relation word that is not a scene object ("left of the plate" with no plate), or None."""
    for m in re.finditer(rf"\b(?:{_RELATION_WORDS})\s+{_ARTICLE}(?P<words>[a-z]+(?:\s+[a-z]+)?)\b", masked):
        words = m.group("words").split()
        if words[0] in _STOP:
            continue
        if len(words) > 1 and words[1] in _STOP | {"on", "in", "at", "of", "so", "please"}:
            words = words[:1]
        return " ".join(words)
    return None


def _facing(take, obj, part_words: Iterable[str]) -> list[Orientation]:
    """``<part> facing <dir>`` phrases, in their several word orders."""
    known = "|".join(sorted({re.escape(w) for w in part_words} | set(_COMMON_PARTS), key=len, reverse=True))
    end = r"(?![\w#])"
    patterns = [
        rf"\b(?:the\s+|its\s+|their\s+)?{_PART_WORD}(?:\s+of\s+{_FILL}{_OBJ})?\s+(?:is\s+|are\s+|should\s+be\s+|"
        rf"to\s+be\s+|being\s+)?{_FACE}\s+(?:to(?:wards?)?\s+|at\s+|in\s+the\s+direction\s+of\s+|into\s+)?"
        rf"(?:the\s+)?{_DIRS}{end}",
        rf"\b(?:with\s+)?(?:the\s+|its\s+|their\s+)?(?P<part>{known})s?(?:\s+of\s+{_FILL}{_OBJ})?\s+"
        rf"(?:to(?:wards?)?|at)\s+(?:the\s+)?{_DIRS}{end}(?!\s+(?:side\s+)?of\b)",
    ]
    out: list[Orientation] = []
    for pattern in patterns:
        for m in take(pattern):
            part = m.group("part")
            if part in _STOP or part.startswith("#"):
                part = None
            raw = re.sub(r"^the\s+", "", m.group("dir").strip())
            ref = re.findall(_OBJ, raw)
            if ref:
                out.append(Orientation("facing", part=part, toward=obj(ref[-1])))
                continue
            word = "back" if raw.startswith("away from") else _DIR_WORDS.get(raw, raw)
            out.append(Orientation("facing", part=part, direction=word))
    return out


def _pick_target(masked: str, mentions: list[str], movable: list[str], relations, orientations) -> str | None:
    """The grammatical object of the first verb, else the first movable mention not used as a reference."""
    refs = {r for rel in relations for r in rel.refs} | {o.toward for o in orientations if o.toward}
    verb = re.search(rf"\b{_VERBS}\b", masked)
    order = [int(k) for k in re.findall(_OBJ, masked[verb.start() :])] if verb else []
    order += [int(k) for k in re.findall(_OBJ, masked)]
    for k in order:
        if mentions[k] in movable and mentions[k] not in refs:
            return mentions[k]
    for name in mentions:
        if name in movable and name not in refs:
            return name
    return None


def _resolve_part(o: Orientation, target: str, parts: Mapping[str, Iterable[str]] | None) -> Orientation:
    """Map a ``facing`` part word onto one of the target's semantic axes (plural/synonym tolerant)."""
    if o.kind != "facing" or parts is None:
        return o
    known = list(parts.get(target, ()))
    if o.part is not None:
        cand = {
            o.part,
            o.part.rstrip("s"),
            {
                "opening": "up",
                "mouth": "up",
                "top": "up",
                "lid": "up",
                "tip": "cap",
                "nozzle": "spout",
                "lip": "spout",
            }.get(o.part, o.part),
        }
        for c in cand:
            if c in known:
                return Orientation("facing", part=c, direction=o.direction, toward=o.toward)
        if o.part in ("front", "face", target):
            pass
        else:
            raise InstructionError(
                f"cannot interpret the instruction: '{target}' has no '{o.part}' part in the scene "
                f"metadata (its semantic axes: {', '.join(known) or 'none'})"
            )
    main = [k for k in known if k != "up"]
    if not main:
        raise InstructionError(
            f"cannot interpret the instruction: it asks '{target}' to face somewhere but the scene "
            f"gives it no semantic axis such as handle or spout"
        )
    return Orientation("facing", part=main[0], direction=o.direction, toward=o.toward)
