"""The consensus with lexical knowledge: aliases by lexical relation, descriptions with other head nouns,
and run_consensus with the real WordNet lexicon."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_consensus import PHI, alias_embeddings, painted_subjects
from wordnet_db import require_wordnet

from trackref3d.consensus.aliases import TrackLabels, scene_aliases, select_aliases
from trackref3d.consensus.describe import GeometryDescriber

# what the lexicon says of a mug's sense (mug.n.04): "cup" and "vase" are no relation of it
MUG_RELATIONS = {"mug": "synonym", "mugs": "synonym", "coffee mug": "hyponym", "container": "hypernym"}


def test_relation_replaces_the_cosine_rule():
    emb = alias_embeddings()
    hist = {"mug": 10, "Mug": 2, "coffee mug": 4, "container": 3, "mugs": 1, "cup": 3}
    assert select_aliases(hist, "mug", PHI, emb) == ("coffee mug", "cup")  # cosine: container 0.34 out, cup 0.71 in
    got = select_aliases(hist, "mug", PHI, emb, relation=MUG_RELATIONS.get)
    assert got == ("coffee mug", "container")  # the hypernym whatever its cosine; the confusion "cup" out
    # rule 3 spares a hypernym: another track named "container" (a false detection) does not take it
    assert select_aliases(hist, "mug", PHI, emb, relation=MUG_RELATIONS.get, other_canonicals=["container"]) == (
        "coffee mug",
        "container",
    )
    assert select_aliases(hist, "mug", PHI, emb, relation=MUG_RELATIONS.get, other_canonicals=["coffee mug"]) == ("container",)


def test_scene_aliases_share_a_hypernym_with_every_track_under_it():
    names = ["apple", "banana", "fruit", "vase"]
    emb = {n: v for n, v in zip(names, np.eye(4))}
    phi = {n: n for n in names}
    tracks = {
        1: TrackLabels({"apple": 8, "fruit": 3}, "apple"),
        2: TrackLabels({"banana": 8, "fruit": 3, "vase": 3}, "banana"),
        3: TrackLabels({"banana": 9}, "banana"),
        4: TrackLabels({"vase": 9, "fruit": 2}, "vase"),
    }
    under_fruit = {1, 2, 3}

    def relation(tid: int, label: str) -> str | None:
        return "hypernym" if label == "fruit" and tid in under_fruit else None

    # cosine rule: "fruit" is kept by three identities and dropped (rule 4); "vase" is another track's label (rule 3)
    assert scene_aliases(tracks, phi, emb, min_similarity=-1.0) == {1: (), 2: (), 3: (), 4: ()}
    got = scene_aliases(tracks, phi, emb, relation=relation, sensed={1, 2, 3, 4})
    # "fruit" names every track under it (track 3 never heard it); the vase's "fruit" is a confusion
    assert got == {1: ("fruit",), 2: ("fruit",), 3: ("fruit",), 4: ()}
    # a track without a sense keeps the cosine rule: the vase keeps "fruit", which then names two unrelated
    # identities and is dropped from all (rule 4)
    got = scene_aliases(tracks, phi, emb, relation=relation, sensed={1, 2, 3}, min_similarity=-1.0)
    assert got == {1: (), 2: (), 3: (), 4: ()}


def test_descriptions_with_other_heads_are_unique_among_their_kind():
    subjects = painted_subjects()  # two mugs, a bowl, a bottle, an apple
    plain = GeometryDescriber(table_extent=(1.0, 0.7)).describe(subjects)
    heads = {
        "mug": ("vessel", "container", "object"),
        "bottle": ("vessel", "container", "object"),
        "bowl": ("dish", "container", "object"),
        "apple": ("edible fruit", "object"),
    }
    named = [dataclasses.replace(s, heads=heads[s.label]) for s in subjects]
    got = GeometryDescriber(table_extent=(1.0, 0.7)).describe(named)
    assert GeometryDescriber(table_extent=(1.0, 0.7), per_head=0).describe(named) == plain
    for s in subjects:
        assert got[s.track_id][: len(plain[s.track_id])] == plain[s.track_id]  # the label's descriptions first, as before
        extra = got[s.track_id][len(plain[s.track_id]) :]
        for h in heads[s.label]:
            said = [t for t in extra if f" {h} " in f" {t} " or t.endswith(f" {h}")]
            assert len(said) <= 2
        assert extra, s.label
    # "the apple" is the only edible fruit: it may be "the edible fruit ..."; the three containers never "the container"
    assert not any(t == "the container" for ts in got.values() for t in ts)
    every = [t for ts in got.values() for t in ts]
    assert len(every) == len(set(every))  # still unambiguous: no text names two tracks


def test_run_consensus_with_the_wordnet_lexicon():
    from trackref3d.consensus import run_consensus
    from trackref3d.language.lexicon import Lexicon, LexiconConfig
    from trackref3d.perception.records import ViewDetections
    from trackref3d.perception.registry import load_text_encoder
    from trackref3d.tracking.records import TrackSet

    db = require_wordnet()
    views = [f"{i:04d}" for i in range(6)]
    labels = [
        ["bottle", "mug"],
        ["bottle", "mug"],
        ["container", "mug"],
        ["bottle", "container"],
        ["container", "vase"],
        ["bottle", "vase"],
    ]
    dets = {v: ViewDetections(v, (20, 20), [(0, 0, 9, 9), (10, 10, 19, 19)], labs, [0.9, 0.8]) for v, labs in zip(views, labels)}
    tracks = TrackSet.from_assignment(views, {v: np.array([0, 1]) for v in views}, "test")
    enc = load_text_encoder("minilm", device="cpu")
    off = run_consensus(tracks, dets, encoder=enc)
    on = run_consensus(tracks, dets, encoder=enc, lexicon=Lexicon(LexiconConfig(aliases="relation"), db=db))
    assert "lexicon" not in off.config and on.config["lexicon"]["aliases"] == "relation"
    assert run_consensus(tracks, dets, encoder=enc, lexicon=Lexicon(db=db)).tracks[0].aliases == ()  # the default: cosine
    assert off.tracks[0].aliases == () and off.tracks[0].sense is None
    bottle, mug = on.tracks[0], on.tracks[1]
    assert bottle.canonical_label == "bottle" and bottle.sense.name == "bottle.n.01"
    assert bottle.aliases == ("container",)  # said twice (cosine 0.34 to "bottle"), a hypernym
    assert mug.aliases == ("container",)  # said of it once only, but a hypernym of it too: given; "vase" a confusion
    assert "vessel" in mug.sense.hypernyms and mug.sense.plurals == ("mugs",)
    assert set(off.tracks[1].descriptions) <= set(mug.descriptions)
