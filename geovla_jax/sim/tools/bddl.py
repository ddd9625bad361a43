"""Reader for LIBERO's BDDL task files (a PDDL-like s-expression text).

    problem = bddl.parse(text, source="libero_goal/turn_on_the_stove.bddl")
    problem.objects          {"akita_black_bowl_1": "akita_black_bowl", ...}   name -> category
    problem.fixtures         {"wooden_cabinet_1": "wooden_cabinet", ...}
    problem.regions          {"wooden_cabinet_1_top_region": Region(...), ...}  keyed by full name
    problem.init, .goal      (Atom("on", ("plate_1", "main_table_plate_region")), ...)
    problem.language         the `(:language ...)` text

A file is `(define (problem NAME) (:domain D) (:language WORDS...) (:regions ...) (:fixtures ...)
(:objects ...) (:obj_of_interest ...) (:init ATOM...) (:goal (And ATOM...)))`. A region is
`(NAME (:target T) (:ranges ((x0 y0 x1 y1) ...)) (:yaw_rotation ((lo hi))))`; predicates name it by
`T_NAME`. Regions with ranges are boxes on a table (or the floor) in that table's frame; regions
without ranges name a part of the target's own model (a drawer, a compartment, a cook region).
Object and fixture lists are PDDL typed lists (`a b - category`). Why a reader of our own: the
project must not depend on LIBERO at run time, and malformed files should fail with the file, line
and field at fault.
"""

from __future__ import annotations

import dataclasses
import re

SECTIONS = (":domain", ":language", ":regions", ":fixtures", ":objects", ":obj_of_interest", ":init", ":goal")
REQUIRED = (":language", ":fixtures", ":objects", ":init", ":goal")
ARITY = {"on": 2, "in": 2, "open": 1, "close": 1, "turnon": 1, "turnoff": 1}


class BDDLError(ValueError):
    """A malformed BDDL text; the message names the source, the line and the field."""


@dataclasses.dataclass(frozen=True)
class Region:
    name: str                     # as declared, e.g. "top_region"
    target: str                   # the fixture or object it belongs to
    ranges: tuple = ()            # ((x_min, y_min, x_max, y_max), ...); () = a part of the target's model
    yaw: tuple | None = None      # (lo, hi) yaw range in radians, or None

    @property
    def full_name(self) -> str:
        return f"{self.target}_{self.name}"


@dataclasses.dataclass(frozen=True)
class Atom:
    predicate: str                # lower case: on, in, open, close, turnon, turnoff, ...
    args: tuple


@dataclasses.dataclass(frozen=True)
class Problem:
    problem: str
    domain: str
    language: str
    regions: dict
    fixtures: dict
    objects: dict
    obj_of_interest: tuple
    init: tuple
    goal: tuple

    def entity(self, name: str) -> tuple[str, Region | None]:
        """(object or fixture name, region or None) that a predicate argument refers to."""
        if name in self.objects or name in self.fixtures:
            return name, None
        region = self.regions.get(name)
        if region is not None and (region.target in self.objects or region.target in self.fixtures):
            return region.target, region
        raise KeyError(name)


# ---------------------------------------------------------------- s-expressions

_TOKEN = re.compile(r"\(|\)|[^\s()]+")


def _tokens(text: str):
    """(token, line) pairs; `;` starts a comment to the end of the line."""
    for line_no, line in enumerate(text.splitlines(), 1):
        line = line.split(";", 1)[0]
        for m in _TOKEN.finditer(line):
            yield m.group(0), line_no


@dataclasses.dataclass
class _List:
    items: list
    line: int


def _read(text: str, source: str) -> _List:
    stack = [_List([], 0)]
    for tok, line in _tokens(text):
        if tok == "(":
            stack.append(_List([], line))
        elif tok == ")":
            if len(stack) == 1:
                raise BDDLError(f"{source}:{line}: unbalanced ')'")
            done = stack.pop()
            stack[-1].items.append(done)
        else:
            stack[-1].items.append((tok, line))
    if len(stack) > 1:
        raise BDDLError(f"{source}:{stack[-1].line}: '(' opened here is never closed")
    top = stack[0].items
    if len(top) != 1 or not isinstance(top[0], _List):
        raise BDDLError(f"{source}: expected exactly one top-level (define ...) form")
    return top[0]


def _atom(x) -> str | None:
    return x[0] if isinstance(x, tuple) else None


def _line(x) -> int:
    return x.line if isinstance(x, _List) else x[1]


def _head(form: _List) -> str | None:
    return _atom(form.items[0]) if form.items else None


def _atoms(form: _List, source: str, what: str) -> list[str]:
    out = []
    for x in form.items:
        if isinstance(x, _List):
            raise BDDLError(f"{source}:{x.line}: {what}: unexpected '(' (expected names)")
        out.append(x[0])
    return out


def _number(tok, source: str, what: str) -> float:
    try:
        return float(tok[0])
    except ValueError:
        raise BDDLError(f"{source}:{tok[1]}: {what}: {tok[0]!r} is not a number") from None


# ---------------------------------------------------------------- sections

def _typed_list(form: _List, source: str, section: str) -> dict:
    """`a b - cat c - cat2` -> {a: cat, b: cat, c: cat2}."""
    names = _atoms(_List(form.items[1:], form.line), source, section)
    out, pending = {}, []
    i = 0
    while i < len(names):
        if names[i] == "-":
            if i + 1 >= len(names) or not pending:
                raise BDDLError(f"{source}:{form.line}: {section}: '-' must follow names and precede a category")
            for n in pending:
                if n in out:
                    raise BDDLError(f"{source}:{form.line}: {section}: {n!r} is declared twice")
                out[n] = names[i + 1]
            pending = []
            i += 2
        else:
            pending.append(names[i])
            i += 1
    if pending:
        raise BDDLError(f"{source}:{form.line}: {section}: {pending} have no '- category'")
    return out


def _region(form: _List, source: str) -> Region:
    name = _atom(form.items[0]) if form.items else None
    if name is None:
        raise BDDLError(f"{source}:{form.line}: :regions: each region is (NAME (:target T) ...)")
    target, ranges, yaw = None, [], None
    for field in form.items[1:]:
        if not isinstance(field, _List) or _head(field) is None:
            raise BDDLError(f"{source}:{_line(field)}: region {name!r}: expected (:field ...)")
        key = _head(field)
        if key == ":target":
            vals = _atoms(_List(field.items[1:], field.line), source, f"region {name!r} :target")
            if len(vals) != 1:
                raise BDDLError(f"{source}:{field.line}: region {name!r}: :target takes one name")
            target = vals[0]
        elif key in (":ranges", ":yaw_rotation"):
            width = 4 if key == ":ranges" else 2
            rows = field.items[1:]
            if len(rows) == 1 and isinstance(rows[0], _List) and all(isinstance(r, _List) for r in rows[0].items):
                rows = rows[0].items                  # ((...) (...)) -> rows
            parsed = []
            for row in rows:
                if not isinstance(row, _List) or len(row.items) != width:
                    n = len(row.items) if isinstance(row, _List) else 1
                    names = "x_min y_min x_max y_max" if width == 4 else "lo hi"
                    raise BDDLError(f"{source}:{_line(row)}: region {name!r} {key}: a row has {n} values, "
                                    f"expected {width} ({names})")
                parsed.append(tuple(_number(v, source, f"region {name!r} {key}") for v in row.items))
            for r in parsed:
                lo_hi = ((r[0], r[2]), (r[1], r[3])) if width == 4 else ((r[0], r[1]),)
                if any(lo > hi for lo, hi in lo_hi):
                    raise BDDLError(f"{source}:{field.line}: region {name!r} {key}: {r} has a minimum above "
                                    "its maximum")
            if key == ":ranges":
                ranges = parsed
            else:
                if len(parsed) != 1:
                    raise BDDLError(f"{source}:{field.line}: region {name!r}: :yaw_rotation takes one (lo hi) row")
                yaw = parsed[0]
        else:
            raise BDDLError(f"{source}:{field.line}: region {name!r}: unknown field {key!r}")
    if target is None:
        raise BDDLError(f"{source}:{form.line}: region {name!r} has no (:target ...)")
    return Region(name=name, target=target, ranges=tuple(ranges), yaw=yaw)


def _predicate(form: _List, source: str, section: str) -> Atom:
    if not form.items or _head(form) is None:
        raise BDDLError(f"{source}:{form.line}: {section}: expected (Predicate args...)")
    pred = _head(form).lower()
    args = tuple(_atoms(_List(form.items[1:], form.line), source, f"{section} ({_head(form)} ...)"))
    if pred in ARITY and len(args) != ARITY[pred]:
        raise BDDLError(f"{source}:{form.line}: {section}: ({_head(form)} ...) takes {ARITY[pred]} "
                        f"argument(s), got {len(args)}")
    return Atom(pred, args)


def _conjunction(form: _List, source: str) -> list[Atom]:
    """(And A B (And C)) -> [A, B, C]; a single atom is a one-goal conjunction."""
    head = (_head(form) or "").lower()
    if head == "and":
        out = []
        for x in form.items[1:]:
            if not isinstance(x, _List):
                raise BDDLError(f"{source}:{x[1]}: :goal: (And ...) takes predicates, got {x[0]!r}")
            out += _conjunction(x, source)
        return out
    if head in ("or", "not", "forall", "exists", "imply"):
        raise BDDLError(f"{source}:{form.line}: :goal: ({_head(form)} ...) is not supported; "
                        "goals are a conjunction (And ...) of predicates")
    return [_predicate(form, source, ":goal")]


def parse(text: str, source: str = "<bddl>") -> Problem:
    """Read one BDDL text; raises BDDLError naming `source`, the line and the field at fault."""
    root = _read(text, source)
    if (_head(root) or "").lower() != "define":
        raise BDDLError(f"{source}:{root.line}: the file must be one (define ...) form")
    sections, problem = {}, None
    for form in root.items[1:]:
        if not isinstance(form, _List) or _head(form) is None:
            raise BDDLError(f"{source}:{_line(form)}: expected (:section ...) inside (define ...)")
        head = _head(form)
        if head.lower() == "problem":
            vals = _atoms(_List(form.items[1:], form.line), source, "(problem ...)")
            problem = vals[0] if vals else ""
            continue
        if head not in SECTIONS:
            raise BDDLError(f"{source}:{form.line}: unknown section {head!r}; known: {', '.join(SECTIONS)}")
        if head in sections:
            raise BDDLError(f"{source}:{form.line}: section {head!r} appears twice")
        sections[head] = form
    missing = [s for s in REQUIRED if s not in sections]
    if missing:
        raise BDDLError(f"{source}: missing section(s) {', '.join(f'({s} ...)' for s in missing)}")

    language = " ".join(_atoms(_List(sections[":language"].items[1:], 0), source, ":language"))
    domain = " ".join(_atoms(_List(sections[":domain"].items[1:], 0), source, ":domain")) \
        if ":domain" in sections else ""
    fixtures = _typed_list(sections[":fixtures"], source, ":fixtures")
    objects = _typed_list(sections[":objects"], source, ":objects")
    both = set(fixtures) & set(objects)
    if both:
        raise BDDLError(f"{source}: {sorted(both)} declared both as fixture and as object")
    regions = {}
    for form in (sections[":regions"].items[1:] if ":regions" in sections else []):
        if not isinstance(form, _List):
            raise BDDLError(f"{source}:{form[1]}: :regions: expected (NAME (:target T) ...), got {form[0]!r}")
        r = _region(form, source)   # a target that is not declared is tolerated until a predicate uses it
        if r.full_name in regions:
            raise BDDLError(f"{source}:{form.line}: region {r.full_name!r} is declared twice")
        regions[r.full_name] = r
    interest = tuple(_atoms(_List(sections[":obj_of_interest"].items[1:], 0), source, ":obj_of_interest")) \
        if ":obj_of_interest" in sections else ()
    init = []
    for f in sections[":init"].items[1:]:
        if not isinstance(f, _List):
            raise BDDLError(f"{source}:{f[1]}: :init: expected (Predicate args...), got {f[0]!r}")
        init.append(_predicate(f, source, ":init"))
    goal_forms = sections[":goal"].items[1:]
    if len(goal_forms) != 1 or not isinstance(goal_forms[0], _List):
        raise BDDLError(f"{source}:{sections[':goal'].line}: :goal takes one (And ...) form")
    goal = tuple(_conjunction(goal_forms[0], source))
    out = Problem(problem=problem or "", domain=domain, language=language, regions=regions, fixtures=fixtures,
                  objects=objects, obj_of_interest=interest, init=tuple(init), goal=goal)
    for section, atoms in ((":init", init), (":goal", goal)):
        for a in atoms:
            for arg in a.args:
                try:
                    out.entity(arg)
                except KeyError:
                    raise BDDLError(f"{source}: {section}: ({a.predicate} {' '.join(a.args)}): {arg!r} is not a "
                                    "declared object, fixture or region of one") from None
    return out


def instruction_from_name(task_name: str) -> str:
    """The instruction LIBERO's benchmark gives a policy: the file name's words, minus a scene prefix.

    "KITCHEN_SCENE10_close_the_top_drawer" -> "close the top drawer";
    "open_the_middle_drawer_of_the_cabinet" -> "open the middle drawer of the cabinet".
    (The `(:language ...)` text inside a file sometimes differs; LIBERO's evaluations use this one.)
    """
    m = re.match(r"^[A-Z][A-Z_]*SCENE\d+_(.*)$", task_name)
    return (m.group(1) if m else task_name).replace("_", " ")


def scene_of(task_name: str, suite: str) -> str:
    """LIBERO's scene of a task: the file-name prefix (KITCHEN_SCENE3), else the suite (one layout)."""
    m = re.match(r"^([A-Z][A-Z_]*SCENE\d+)_", task_name)
    return m.group(1) if m else suite
