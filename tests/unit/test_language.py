"""The expert's templated correspondence language (aba_proto.language)."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aba_proto.language import (
    EDGE_KINDS,
    KINDS,
    TEMPLATES_HELP,
    Correspondence,
    Feature,
    LanguageError,
    parse,
    render,
    resolve_label,
)

LABELS = ["background", "table", "robot", "wiper", "mug", "crumpled paper", "m&ms", "doritos", "crumpled napkin",
          "thumb tacks", "pen", "marker", "pencil", "battery", "jenga block"]


def F(x: str, y: str, kind: str = "overlap") -> Feature:
    return Feature(x, y, kind)


@pytest.mark.parametrize(("text", "expected"), [
    ("match doritos with m&ms", [F("doritos", "m&ms")]),
    ("overlap pencil with pen", [F("pencil", "pen")]),
    ("align left edge of pencil with pen", [F("pencil", "pen", "left")]),
    ("align left and right edges of battery with marker", [F("battery", "marker", "left"),
                                                           F("battery", "marker", "right")]),
    ("align top of block with marker", [F("jenga block", "marker", "top")]),
    ("align base of the Jenga Block with the marker", [F("jenga block", "marker", "base")]),
    ("align bottom edge of battery with marker", [F("battery", "marker", "base")]),
    ("MATCH Doritos WITH M&M's", [F("doritos", "m&ms")]),
    ("match dorito to mms", [F("doritos", "m&ms")]),
    ("overlap the segments of the crumpled napkin with the paper segment", [F("crumpled napkin", "crumpled paper")]),
    ("match thumb tack with paper", [F("thumb tacks", "crumpled paper")]),
    ("overlap gripper with robot", [F("robot", "robot")]),
    ("overlap cup with mug", [F("mug", "mug")]),
])
def test_templates(text: str, expected: list[Feature]) -> None:
    c = parse(text, LABELS, LABELS)
    assert not c.is_pass
    assert list(c.features) == expected


def test_pass() -> None:
    for text in ("pass", "PASS", "  Pass.  ", "\npass\n"):
        c = parse(text)
        assert c.is_pass and c.features == ()
    assert render(Correspondence.passing()) == "pass"


def test_clauses_combine_and_labelless_align() -> None:
    c = parse("match pencil with pen\nalign left edge", LABELS, LABELS)
    assert c.features == (F("pencil", "pen"), F("pencil", "pen", "left"))
    # separators: ';', '. ', ', and', 'and then'; label-less align applies to all pairs, in order
    c = parse("align top and base; match battery with marker. overlap mug with mug, and align left edges",
              LABELS, LABELS)
    assert c.features == (
        F("battery", "marker", "top"), F("battery", "marker", "base"), F("mug", "mug", "top"),
        F("mug", "mug", "base"), F("battery", "marker"), F("mug", "mug"), F("battery", "marker", "left"),
        F("mug", "mug", "left"),
    )
    c = parse("match pencil with pen and then align right edges of segments", LABELS, LABELS)
    assert c.features == (F("pencil", "pen"), F("pencil", "pen", "right"))
    # duplicates collapse, first occurrence kept
    c = parse("match pen with pen; overlap pen with pen; align left of pen with pen; align left edge")
    assert c.features == (F("pen", "pen"), F("pen", "pen", "left"))
    assert c.pairs == (("pen", "pen"),)


def test_without_vocabulary_labels_are_normalised_text() -> None:
    c = parse("match  The Blue  Widget with a  pen segment")
    assert c.features == (F("blue widget", "pen"),)


@pytest.mark.parametrize(("text", "needle"), [
    ("", "empty description"),
    ("   ;  \n ", "empty description"),
    ("hello there", "unknown clause"),
    ("match doritos", "expected 'match <ood label> with <id label>'"),
    ("overlap with pen", "expected 'overlap"),
    ("align middle of pen with pen", "cannot read the edges"),
    ("align left edge", "without labels needs"),
    ("pass; match pen with pen", "'pass' must be the whole description"),
    ("match foo with pen", "unknown OOD label 'foo'"),
    ("match pen with pencil sharpener", "unknown ID label"),
    ("match crumpled with paper", "ambiguous OOD label 'crumpled'"),
])
def test_errors(text: str, needle: str) -> None:
    with pytest.raises(LanguageError) as exc:
        parse(text, LABELS, LABELS)
    msg = str(exc.value)
    assert needle in msg
    assert "match <ood label> with <id label>" in msg  # the accepted forms are listed
    if needle.startswith(("unknown OOD", "unknown ID", "ambiguous")):
        assert "labels: background, table, robot" in msg  # the known labels are listed


def test_id_vocabulary_is_separate() -> None:
    with pytest.raises(LanguageError, match="unknown ID label 'pencil'"):
        parse("match pencil with pencil", LABELS, ["pen", "marker", "mug", "robot"])
    assert resolve_label("Pens", ["pen", "pencil"]) == "pen"
    assert resolve_label("pencils", ["pen", "pencil"]) == "pencil"


def test_feature_and_correspondence_validation() -> None:
    with pytest.raises(ValueError):
        Feature("pen", "pen", "middle")
    with pytest.raises(ValueError):
        Feature("pen with cap", "pen")
    with pytest.raises(ValueError):
        Correspondence(())
    with pytest.raises(ValueError):
        Correspondence((F("pen", "pen"),), is_pass=True)
    assert Feature(" Jenga  Block ", "PEN").ood_label == "jenga block"


def test_help_mentions_every_template() -> None:
    for word in ("match", "overlap", "align", "left", "right", "top", "base", "pass"):
        assert word in TEMPLATES_HELP
    # every example in the help parses
    examples = TEMPLATES_HELP.split("Examples:")[1].strip().splitlines()
    for line in examples:
        if line.strip() and line.strip() != "align left edge":
            parse(line, LABELS, LABELS)


# ----------------------------------------------------------------------------- property tests
_features = st.builds(Feature, st.sampled_from(LABELS), st.sampled_from(LABELS), st.sampled_from(KINDS))


@settings(max_examples=200, deadline=None)
@given(st.lists(_features, min_size=1, max_size=6))
def test_render_parse_round_trip(feats: list[Feature]) -> None:
    c = Correspondence(tuple(feats))
    assert parse(render(c), LABELS, LABELS) == c
    assert parse(render(c)) == c  # also without a vocabulary
    assert parse(render(c).replace("\n", "; ").upper(), LABELS, LABELS) == c


_words = st.sampled_from(["match", "overlap", "align", "pass", "with", "to", "of", "the", "left", "right", "top",
                          "base", "bottom", "and", "edge", "edges", "segments", ";", ".", ",", "\n", "then",
                          "pen", "jenga", "block", "m&ms", "crumpled", "&", "'", "x", *EDGE_KINDS])


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.text(max_size=80), st.lists(_words, max_size=14).map(" ".join)))
def test_fuzz_only_language_errors(text: str) -> None:
    for vocab in (None, LABELS):
        try:
            c = parse(text, vocab, vocab)
        except LanguageError:
            continue
        assert isinstance(c, Correspondence)
        assert c.is_pass or len(c.features) >= 1
        assert parse(render(c), vocab, vocab) == c
