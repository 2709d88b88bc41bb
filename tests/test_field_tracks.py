"""Queries that name a class or a relation: the phrase parser, the rules over a field's tracks, their
place in text resolution (plain data, no torch), and the held-out SynthRef groups that measure them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from trackref3d.field.resolve import TextResolver
from trackref3d.field.tracks import TrackFacts, TrackRules
from trackref3d.language.parsing import Relational, class_term, parse_relational

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lexicon():
    from wordnet_db import require_wordnet

    from trackref3d.language.lexicon import Lexicon

    return Lexicon(db=require_wordnet())


def test_the_parser_reads_class_and_relational_phrases():
    assert [class_term(t) for t in ("the containers", "All the MUGS", "both of the bottles", "vessels")] == [
        "containers",
        "mugs",
        "bottles",
        "vessels",
    ]
    assert class_term("the") is None and class_term("the mug to the left of the red bowl") is None
    assert parse_relational("the largest object on the table") == Relational("object", "extreme", "largest")
    assert parse_relational("The biggest object.") == Relational("object", "extreme", "largest")
    assert parse_relational("the largest of the six objects") == Relational("objects", "extreme", "largest")
    assert parse_relational("the object furthest to the left") == Relational("object", "extreme", "leftmost")
    assert parse_relational("of all the objects, the tallest one") == Relational("objects", "extreme", "tallest")
    assert parse_relational("the object behind the vase") == Relational("object", "behind", None, "the vase")
    assert parse_relational("the thing that is to the left of the red mug") == Relational("thing", "left_of", None, "the red mug")
    assert parse_relational("the object on the plate") == Relational("object", "on_top_of", None, "the plate")
    assert parse_relational("the object closest to the bowl") == Relational("object", "closest_to", None, "the bowl")
    # places on the table name no object; a superlative with a relation is two conditions
    assert parse_relational("the object on the left side of the table") is None
    assert parse_relational("the object on the table") is None
    assert parse_relational("the largest object behind the vase") is None
    assert parse_relational("the red mug") is None


def _scene(lexicon) -> list[TrackFacts]:
    """Two mugs, a bottle, a box, a vase and a one-view track the field was not trained on (no texts):
    canonical frame, metres; the box is the largest, the bottle stands behind the vase."""

    def sense(label):
        return lexicon.sense(label).offset

    return [
        TrackFacts(1, "mug", ("mug", "mugs", "the left mug"), sense("mug"), (-0.30, 0.0, 0.05), (0.08, 0.08, 0.10)),
        TrackFacts(2, "mug", ("mug", "mugs", "the right mug"), sense("mug"), (0.30, 0.0, 0.05), (0.08, 0.08, 0.10)),
        TrackFacts(3, "bottle", ("bottle", "the bottle"), sense("bottle"), (0.0, 0.25, 0.11), (0.07, 0.07, 0.22)),
        TrackFacts(4, "box", ("box", "the box"), sense("box"), (0.0, -0.30, 0.06), (0.18, 0.16, 0.12)),
        TrackFacts(5, "vase", ("vase", "the vase"), sense("vase"), (0.0, 0.0, 0.09), (0.10, 0.10, 0.18)),
        TrackFacts(6, "bowl", (), sense("bowl"), (0.4, 0.4, 0.03), (0.5, 0.5, 0.5)),
    ]


def test_class_queries_cover_every_track_the_lexicon_relates(lexicon):
    rules = TrackRules(_scene(lexicon), lexicon)
    mugs = rules.match("the mugs")
    assert mugs is not None and mugs.how == "class" and mugs.tracks == (1, 2) and mugs.answers == ("mug",)
    # a hypernym covers every track under it, answered by texts only those tracks carry
    containers = rules.match("all the containers")
    expected = tuple(t.track_id for t in rules.tracks if lexicon.relation("container", t.sense) == "hypernym")
    assert containers is not None and containers.tracks == expected and len(expected) >= 3
    assert {rules.text[k] for k in ("mug", "bottle", "box")} & set(containers.answers)
    assert all(rules.carriers[a.lower()] <= set(expected) for a in containers.answers)
    assert "hypernym 'containers'" in containers.rule
    # a word no track is under, and a phrase that is no class, do not match
    assert rules.match("the apples") is None and rules.match("the red mug") is None


def test_relations_with_a_generic_head_resolve_over_every_track(lexicon):
    rules = TrackRules(_scene(lexicon), lexicon)
    for query, track, answer in [
        ("the largest object on the table", 4, "box"),
        ("the tallest object", 3, "bottle"),
        ("the object furthest to the left", 1, "the left mug"),
        ("the object behind the vase", 3, "bottle"),
        ("the object in front of the vase", 4, "box"),
        ("the object that is to the right of the vase", 2, "the right mug"),
        ("the object closest to the box", 5, "vase"),
        ("the thing next to the left mug", 5, "vase"),
    ]:
        m = rules.match(query)
        assert m is not None and m.how == "relation" and m.tracks == (track,) and m.answers == (answer,), (query, m)
    assert rules.match("the object behind the vase").rule == "behind track 5 ('the vase')"
    # a head that is not generic, a reference no track is, an ambiguous one: not this rule
    assert rules.match("the container behind the vase") is None
    assert rules.match("the object behind the banana") is None
    assert rules.match("the object behind the mug") is None
    assert rules.is_generic("object") and rules.is_generic("thing") and not rules.is_generic("container")


def test_resolution_tries_the_track_rules_after_the_training_texts_and_before_the_back_offs(lexicon):
    tracks = _scene(lexicon)
    texts = list(dict.fromkeys(t for f in tracks for t in f.texts))
    built = []

    def rules(lex):
        built.append(lex)
        return TrackRules(tracks, lex)

    resolver = TextResolver.of(texts, lexicon=lexicon, tracks=rules)
    assert resolver.loaded_rules is None
    got = {r.query: r for r in resolver.resolve(["mugs", "the containers", "the object behind the vase", "the vessel"])}
    assert built == [lexicon] and resolver.loaded_rules is not None
    assert got["mugs"].how == "trained" and got["mugs"].tracks == ()
    assert got["the containers"].how == "class" and got["the containers"].rule.startswith("hypernym")
    behind = got["the object behind the vase"]
    assert behind.how == "relation" and behind.tracks == (3,) and behind.answers == ("bottle",)
    assert got["the vessel"].how == "class"  # a hypernym of the mugs and the vase: every one of them
    # the rules run with the lexical back-off only
    (plain,) = resolver.resolve(["the object behind the vase"], lexicon=False)
    assert plain.how == "as-is" and plain.tracks == () and plain.rule is None


def test_the_track_rules_import_no_torch():
    code = "import sys, trackref3d.field.tracks, trackref3d.language.parsing; print('torch' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", out.stderr


# ---- the held-out groups on a tiny SynthRef scene


@pytest.fixture(scope="module")
def tiny_synthref(tmp_path_factory):
    from trackref3d.synth import load_synthref
    from trackref3d.synth.generate import SceneParams, make_scene

    out = str(tmp_path_factory.mktemp("heldout") / "scene")
    make_scene(out, SceneParams.profile("tiny", seed=4, objects=6, views=2, width=48, height=36))
    return load_synthref(out)


def test_the_class_and_relational_groups_are_held_out_and_agree_with_the_rules(tiny_synthref, lexicon):
    from trackref3d.eval.heldout import category_senses, class_queries, contains, generic_noun, relational_queries
    from trackref3d.language.lexicon import Lexicon, LexiconConfig

    synth = tiny_synthref
    test = Lexicon(LexiconConfig(split="test-half"), db=lexicon.db)
    senses = category_senses(test, [o.category for o in synth.objects])
    trained = [d for o in synth.objects for d in o.descriptions[:2]] + [o.category for o in synth.objects]
    classes = class_queries(synth, trained, test, senses)
    relational = relational_queries(synth, trained, test, senses)
    assert classes and relational
    for q in classes:
        word = q.text.removeprefix("the ")
        assert q.group == "class" and len(q.objects) >= 2 and test.keeps(word)
        assert not any(contains(t, word) for t in trained)
        assert set(q.objects) == {
            o.id for o in synth.objects if test.relation(word, senses[o.category].offset) in ("synonym", "hypernym")
        }
    # a training text that says a word holds it out
    said = classes[0].text.removeprefix("the ")
    assert said not in {q.text.removeprefix("the ") for q in class_queries(synth, [*trained, f"a {said}"], test, senses)}
    head = generic_noun(test, senses, [o.category for o in synth.objects])
    assert head == "object" and not any(q.text in trained for q in relational)
    assert len({q.text for q in relational}) == len(relational)
    # the rules, given the ground truth as tracks, pick each query's object
    facts = [
        TrackFacts(o.id, o.category, (o.category, *o.descriptions), senses[o.category].offset, o.centroid, o.size)
        for o in synth.objects
    ]
    rules = TrackRules(facts, lexicon)
    for q in relational:
        m = rules.match(q.text)
        assert m is not None and m.how == "relation" and m.tracks == q.objects, (q.text, m)
    for q in classes:
        m = rules.match(q.text)
        assert m is not None and m.how == "class" and m.tracks == q.objects, (q.text, m)
