"""How a person's answer is read, the same for the web console and the terminal: against the
matcher's vocabularies, as a template or as a plain sentence (:mod:`.plain`).

Vocabularies are the matcher's: OOD labels are every catalogue label but the background and the
table (and every label of the sim's own table, a user's objects too), ID labels the robot, the
task's fixture and the objects of the task's ID conditions (what the matcher's mask index holds;
the index's own label list when the gateway has the checkpoints). :func:`read_answer` parses with
:func:`aba_proto.language.parse` against them, so what it accepts is what the matcher accepts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from aba_domain.catalog import FIXTURES, NON_MASK_LABELS, Catalog, default_catalog
from aba_proto import FeedbackRequest
from aba_proto.language import TEMPLATES_HELP, LanguageError, parse, render

from .plain import read_plain

#: the forms an answer takes, the short list shown with a suggestion
FORMS = ("match <object> with <ID object>", "overlap <object> with <ID object>",
         "align left and right edges of <object> with <ID object>", "pass")


@dataclass(frozen=True)
class Vocabulary:
    """The labels an answer is parsed against, and those in view."""

    ood: tuple[str, ...]
    id: tuple[str, ...]
    in_view: tuple[str, ...]

    def as_json(self) -> dict[str, list[str]]:
        return {"ood": list(self.ood), "id": list(self.id), "in_view": list(self.in_view)}


def _vocabularies(catalog: Catalog, task: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    ood = tuple(v for v in catalog.labels().values() if v not in NON_MASK_LABELS)
    ids = ["robot", FIXTURES.get(task, "")]
    for cond in catalog.id_conditions(task):
        ids.append(catalog.object(cond.object).label)
    return ood, tuple(dict.fromkeys(x for x in ids if x))


def vocabulary(req: FeedbackRequest, catalog: Catalog | None = None,
               index_labels: Sequence[str] | None = None) -> Vocabulary:
    """The matcher's vocabularies for ``req.task`` (module docstring) and the labels in view;
    ``index_labels``: the task's mask index labels, the matcher's own ID vocabulary, when known."""
    try:
        ood, ids = _vocabularies(catalog or default_catalog(), req.task)
    except Exception:  # an unknown task: no vocabulary, labels kept as written
        ood, ids = (), ()
    if index_labels:
        ids = tuple(index_labels)
    named = [n for n in req.label_names if n and n not in NON_MASK_LABELS]  # the sim's own table (user objects too)
    ood = tuple(dict.fromkeys([*ood, *named, *req.labels]))
    return Vocabulary(ood, ids, tuple(req.labels))


def suggestion(vocab: Vocabulary) -> str:
    """A template to start from for the objects in view, or the first form."""
    seen = [lb for lb in vocab.in_view if lb not in vocab.id]
    ids = [lb for lb in vocab.id if lb not in ("robot", *FIXTURES.values())]
    if seen and ids:
        return f"match {seen[0]} with {ids[0]}"
    return FORMS[0]


def read_answer(text: str, vocab: Vocabulary) -> dict[str, Any]:
    """``text`` read as the matcher would. ``ok``: it parses (``text`` the canonical template text,
    ``pairs`` what it pairs), or it is a plain sentence that maps onto the templates (``mapped``,
    with the template text to confirm). Else ``error`` (the parser's first line), ``suggestion``
    (a template for the objects in view), ``forms`` (the short list) and ``help`` (the grammar);
    and, for a sentence that names no object while several are in view, ``choices``: the
    template for each of them, to pick from."""
    ood, ids = (list(vocab.ood) or None), (list(vocab.id) or None)
    try:
        corr = parse(text, ood, ids)
        mapped = ""
    except LanguageError as exc:
        plain = read_plain(text, vocab.ood, vocab.id, vocab.in_view)
        corr = None
        if plain.template is not None:
            try:
                corr, mapped = parse(plain.template, ood, ids), plain.template
            except LanguageError:
                corr = None
        if corr is None:
            first, _, rest = str(exc).partition("\n")
            out: dict[str, Any] = {"ok": False, "error": first, "suggestion": suggestion(vocab), "forms": list(FORMS),
                                   "help": rest.strip() or TEMPLATES_HELP}
            if plain.choices:
                out["error"] = f"which object do you mean: {' or '.join(lb for lb, _ in plain.choices)}?"
                out["choices"] = [{"ood": lb, "text": t} for lb, t in plain.choices]
            return out
    pairs = []
    for ood_label, id_label in corr.pairs:
        kinds = [f.kind for f in corr.features if (f.ood_label, f.id_label) == (ood_label, id_label)]
        pairs.append({"ood": ood_label, "id": id_label, "kinds": kinds, "in_view": ood_label in vocab.in_view})
    return {"ok": True, "pass": corr.is_pass, "text": mapped or text.strip(), "canonical": render(corr),
            "mapped": bool(mapped), "pairs": pairs}
