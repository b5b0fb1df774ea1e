"""The expert's templated correspondence language (shared by the expert gateway and the matcher).

The paper (Sec. 4.2, Baselines) decodes the expert's text *l* into correspondence features φ_l from
five templates: (1) match OOD label X with ID label Y, (2) overlap segments of X with Y, (3) align
left/right edge(s) of segments, (4) align top/base of segments, (5) "pass". This module is that
decoder: ``parse(text) -> Correspondence`` and its inverse ``render``. ``TEMPLATES_HELP`` is the
user-facing grammar (printed by ``aba expert --templates``); keep it in step with the code.

A :class:`Correspondence` is an ordered, duplicate-free tuple of :class:`Feature` s
``(ood_label, id_label, kind)``, ``kind`` ∈ ``KINDS`` = overlap | left | right | top | base, each of
which the matcher turns into one IoU term of the functional alignment f = Σ_j IoU(ω_j, ω̂_j); or
the "pass" marker (``is_pass``, no features): the expert does not refine the correspondence.

Decisions (documented in ``TEMPLATES_HELP`` too):

* ``match X with Y`` pairs the OOD label X with the ID label Y and contributes an ``overlap``
  feature (the whole masks are compared: "lift the pixels labelled X and pair them with the pixels
  labelled Y"). ``overlap X with Y`` is the same feature, spelled as template (2).
* ``align <edges>`` without labels applies to every label pair named anywhere in the same text
  (by match, overlap or a labelled align), in order of first mention; with no pair named it is
  an error.
* Labels are resolved against the vocabularies ``ood_labels`` / ``id_labels`` when given
  (case-insensitive; articles, plurals, "segment(s)"/"mask(s)" and a few aliases tolerated; a
  unique partial name such as "block" for "jenga block" is accepted; an ambiguous one is an
  error). Without a vocabulary a label is kept as normalised text (lower case, single spaces,
  articles and "segment(s) of" removed).
* "pass" must be the whole description. Empty text is an error (the caller decides what an
  absent description means).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = [
    "EDGE_KINDS",
    "KINDS",
    "TEMPLATES_HELP",
    "Correspondence",
    "Feature",
    "LanguageError",
    "parse",
    "render",
    "resolve_label",
]

#: Feature kinds, in canonical order. ``overlap`` compares whole masks; the others edge strips.
KINDS: tuple[str, ...] = ("overlap", "left", "right", "top", "base")
EDGE_KINDS: tuple[str, ...] = KINDS[1:]

TEMPLATES_HELP = """\
Correspondence templates (case-insensitive; one clause per line, or clauses separated by ';'):

  match <ood label> with <id label>          the OOD object plays the role of the ID object
                                             (whole segments compared, = overlap)
  overlap <ood label> with <id label>        overlap the segments of the two objects
  align <edges> of <ood label> with <id label>
                                             align edge strips of the two segments
  align <edges>                              ... of every pair named elsewhere in the text
  pass                                       no refinement (alone)

  <edges>: left | right | top | base (or bottom), joined by 'and' / ',' / '&',
           optionally followed by 'edge(s)' / 'side(s)'; e.g. 'left edge',
           'left and right edges', 'top and base'. Left/right/top/base are image directions.

Tolerated: 'the', 'a', 'an'; 'segment(s) of' / 'mask(s) of' / trailing 'segment(s)';
'to' or 'onto' instead of 'with'; singular/plural label forms; a unique part of a label
('block' for 'jenga block'); 'gripper' or 'hand' for 'robot', 'cup' for 'mug'. Clauses may also
be joined by '. ' or by ', and' / 'and then' before a new verb.

Examples:
  match doritos with m&ms
  overlap pencil with pen
  align left edge of pencil with pen
  align left and right edges of battery with marker
  match jenga block with marker; align top of block with marker
  match pencil with pen
  align left edge
  pass
"""


class LanguageError(ValueError):
    """The text does not follow the templates; the message says why and lists the accepted forms
    (and, for an unknown or ambiguous label, the known labels)."""


def _norm_text(s: str) -> str:
    return " ".join(s.lower().split())


_LABEL_FORBIDDEN = re.compile(r"[;\n\r]|\.(?:\s|$)|\b(?:with|to|onto)\b")


@dataclass(frozen=True)
class Feature:
    """One correspondence feature: compare the ``kind`` region of the OOD segment labelled
    ``ood_label`` with that of the ID segment labelled ``id_label``."""

    ood_label: str
    id_label: str
    kind: str = "overlap"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"feature kind {self.kind!r} not in {KINDS}")
        for name in ("ood_label", "id_label"):
            raw = getattr(self, name)
            if not isinstance(raw, str):
                raise ValueError(f"{name} must be a string, got {type(raw).__name__}")
            value = _norm_text(raw)
            if not value or _LABEL_FORBIDDEN.search(value):
                raise ValueError(f"{name} {raw!r} is empty or contains a separator/keyword")
            object.__setattr__(self, name, value)


@dataclass(frozen=True)
class Correspondence:
    """Decoded expert description: ordered unique ``features``, or ``is_pass`` (no features)."""

    features: tuple[Feature, ...] = ()
    is_pass: bool = False

    def __post_init__(self) -> None:
        feats = tuple(self.features)
        if any(not isinstance(f, Feature) for f in feats):
            raise ValueError("features must be Feature instances")
        if len(set(feats)) != len(feats):
            feats = tuple(dict.fromkeys(feats))
        object.__setattr__(self, "features", feats)
        if self.is_pass and feats:
            raise ValueError("a 'pass' correspondence has no features")
        if not self.is_pass and not feats:
            raise ValueError("a correspondence has features or is 'pass'")

    @classmethod
    def passing(cls) -> Correspondence:
        return cls((), is_pass=True)

    @property
    def pairs(self) -> tuple[tuple[str, str], ...]:
        """Distinct (ood_label, id_label) pairs, in order of first appearance."""
        return tuple(dict.fromkeys((f.ood_label, f.id_label) for f in self.features))

    @property
    def ood_labels(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.ood_label for f in self.features))

    @property
    def id_labels(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.id_label for f in self.features))

    def __len__(self) -> int:
        return len(self.features)


# ----------------------------------------------------------------------------- parsing
_VERBS = r"(?:match|overlap|align|pass)"
_SPLIT = re.compile(
    r"\s*(?:;|\n|\r|\.(?=\s|$)|,?\s+and\s+then\s+(?=" + _VERBS + r"\b)|,?\s+and\s+(?=" + _VERBS
    + r"\b)|,\s*(?=" + _VERBS + r"\b)|\bthen\s+(?=" + _VERBS + r"\b))\s*"
)
_WITH = r"\s+(?:with|to|onto)\s+"
_MATCH = re.compile(r"^(match|overlap)\s+(.+?)" + _WITH + r"(.+)$")
_ALIGN = re.compile(r"^align\s+(.+)$")
_EDGE_WORDS = {"left": "left", "right": "right", "top": "top", "base": "base", "bottom": "base"}
_EDGE_LIST = re.compile(
    r"^(?:the\s+|both\s+)?((?:left|right|top|base|bottom)(?:\s*(?:,|&|\band\b|/)\s*(?:the\s+)?"
    r"(?:left|right|top|base|bottom))*)(?:\s+(?:edges?|sides?|ends?))?(?:\s+(.*))?$"
)
_ARTICLE = re.compile(r"^(?:the|a|an)\s+")
_PREFIX = re.compile(r"^(?:(?:the|a|an)\s+)?(?:segments?|masks?|regions?)\s+of\s+")
_SUFFIX = re.compile(r"\s+(?:segments?|masks?|regions?)$")
_NO_LABEL_TAIL = re.compile(r"^(?:of\s+)?(?:(?:the|all|both)\s+)?(?:segments?|masks?|objects?)?$")


def _error(msg: str, extra: str = "") -> LanguageError:
    text = f"{msg}\n\n{TEMPLATES_HELP}"
    if extra:
        text += f"\n{extra}"
    return LanguageError(text)


def _clean_label(raw: str) -> str:
    s = _norm_text(raw).strip(" .,'\"")
    s = s.replace(" & ", "&").replace("’", "'")
    for _ in range(3):
        s2 = _SUFFIX.sub("", _PREFIX.sub("", _ARTICLE.sub("", s))).strip()
        if s2 == s:
            break
        s = s2
    return s


def _singular(word: str) -> str:
    w = word.replace("'", "").replace("&", "")
    if len(w) > 4 and w.endswith("ies"):
        return w[:-3] + "y"
    if len(w) > 3 and w.endswith(("xes", "ches", "shes", "sses")):
        return w[:-2]
    if len(w) > 2 and w.endswith("s") and not w.endswith("ss"):
        return w[:-1]
    return w


def _key(label: str) -> tuple[str, ...]:
    s = _norm_text(label).replace(" & ", "&").replace(" and ", "&")
    return tuple(_singular(w) for w in re.split(r"[\s\-_]+", s) if w)


_ALIASES: dict[tuple[str, ...], tuple[str, ...]] = {
    ("gripper",): ("robot",),
    ("hand",): ("robot",),
    ("arm",): ("robot",),
    ("cup",): ("mug",),
}


def resolve_label(text: str, vocabulary: Iterable[str] | None, side: str = "") -> str:
    """Map the expert's label text to a vocabulary label (see module docstring); without a
    vocabulary return the normalised text. Raises ``LanguageError`` when unknown or ambiguous."""
    label = _clean_label(text)
    if not label or _LABEL_FORBIDDEN.search(label):
        raise _error(f"missing or malformed {side + ' ' if side else ''}label in {text!r}")
    if vocabulary is None:
        return label
    vocab = list(dict.fromkeys(_norm_text(v) for v in vocabulary))
    known = "known " + (side + " " if side else "") + "labels: " + ", ".join(vocab)
    key = _key(label)
    keys = {v: _key(v) for v in vocab}
    exact = [v for v, k in keys.items() if k == key]
    if not exact and key in _ALIASES:
        exact = [v for v, k in keys.items() if k == _ALIASES[key]]
    if len(exact) == 1:
        return exact[0]
    if not exact:
        # a unique label that contains all the given words (in order), e.g. "block" → "jenga block"
        def contains(k: tuple[str, ...]) -> bool:
            it = iter(k)
            return all(w in it for w in key)

        exact = [v for v, k in keys.items() if contains(k)]
        if len(exact) == 1:
            return exact[0]
    if not exact:
        raise _error(f"unknown {side + ' ' if side else ''}label {label!r}", known)
    raise _error(f"ambiguous {side + ' ' if side else ''}label {label!r}: could be {', '.join(exact)}", known)


def _feat(ood_label: str, id_label: str, kind: str) -> Feature:
    try:
        return Feature(ood_label, id_label, kind)
    except ValueError as exc:  # a vocabulary label the grammar cannot carry
        raise _error(str(exc)) from exc


def _edges(spec: str) -> list[str]:
    return list(dict.fromkeys(_EDGE_WORDS[w] for w in re.findall(r"left|right|top|base|bottom", spec)))


def _split_clauses(text: str) -> list[str]:
    return [c.strip(" .,") for c in _SPLIT.split(_norm_text(text.replace("\r", "\n").replace("\n", " ; ")))
            if c and c.strip(" .,")]


def parse(text: str, ood_labels: Sequence[str] | None = None, id_labels: Sequence[str] | None = None,
          ) -> Correspondence:
    """Decode the expert's ``text`` into a :class:`Correspondence` (grammar: ``TEMPLATES_HELP``).

    ``ood_labels`` / ``id_labels``: the label vocabularies of the OOD and the ID side; when given,
    labels resolve to their exact spelling there. Raises ``LanguageError`` only.
    """
    if not isinstance(text, str):
        raise _error(f"description must be text, got {type(text).__name__}")
    clauses = _split_clauses(text)
    if not clauses:
        raise _error("empty description")
    if any(c == "pass" for c in clauses):
        if len(clauses) > 1:
            raise _error("'pass' must be the whole description")
        return Correspondence.passing()
    feats: list[Feature] = []
    pending: list[tuple[int, list[str]]] = []  # label-less aligns: (position, edges)
    for clause in clauses:
        m = _MATCH.match(clause)
        if m:
            verb, x, y = m.groups()
            feats.append(_feat(resolve_label(x, ood_labels, "OOD"), resolve_label(y, id_labels, "ID"),
                                 "overlap"))
            continue
        m = _ALIGN.match(clause)
        if m:
            rest = m.group(1)
            em = _EDGE_LIST.match(rest)
            if not em:
                raise _error(f"cannot read the edges in {clause!r} (use left, right, top, base)")
            edges, tail = _edges(em.group(1)), (em.group(2) or "").strip()
            if _NO_LABEL_TAIL.match(tail):
                pending.append((len(feats), edges))
                continue
            lm = re.match(r"^(?:of\s+)?(.+?)" + _WITH + r"(.+)$", tail)
            if not lm:
                raise _error(f"cannot read {clause!r}: expected 'align <edges> of <ood label> with <id label>'")
            x = resolve_label(lm.group(1), ood_labels, "OOD")
            y = resolve_label(lm.group(2), id_labels, "ID")
            feats.extend(_feat(x, y, e) for e in edges)
            continue
        verb = clause.split(" ", 1)[0]
        if verb in ("match", "overlap"):
            raise _error(f"cannot read {clause!r}: expected '{verb} <ood label> with <id label>'")
        raise _error(f"unknown clause {clause!r}")
    if pending:
        pairs = list(dict.fromkeys((f.ood_label, f.id_label) for f in feats))
        if not pairs:
            raise _error("'align <edges>' without labels needs a 'match X with Y' (or another labelled) clause")
        out: list[Feature] = []
        pos = 0
        for at, edges in pending:
            out.extend(feats[pos:at])
            pos = at
            out.extend(_feat(x, y, e) for x, y in pairs for e in edges)
        out.extend(feats[pos:])
        feats = out
    return Correspondence(tuple(feats))


def render(correspondence: Correspondence) -> str:
    """Canonical text, one clause per line: ``overlap X with Y`` / ``align <edge> edge of X with Y``
    / ``pass``. ``parse(render(c)) == c`` (with labels from the same vocabulary)."""
    if correspondence.is_pass:
        return "pass"
    lines = []
    for f in correspondence.features:
        if f.kind == "overlap":
            lines.append(f"overlap {f.ood_label} with {f.id_label}")
        else:
            lines.append(f"align {f.kind} edge of {f.ood_label} with {f.id_label}")
    return "\n".join(lines)
