"""The WordNet lexicon on the real WordNet 3.0 database: reading, morphology, senses, relations, halves,
back-off, and the typed error without a database."""

from __future__ import annotations

import pytest
from wordnet_db import require_wordnet

from trackref3d.errors import ConfigError, TrackRef3DError
from trackref3d.field.backoff import LexicalBackoff
from trackref3d.language.lexicon import Lexicon, LexiconConfig, encoder_similarity, load_lexicon
from trackref3d.language.wordnet import LexiconError, wordnet


@pytest.fixture(scope="module")
def lexicon() -> Lexicon:
    return Lexicon(db=require_wordnet())


@pytest.fixture(scope="module")
def similarity():
    from trackref3d.perception.registry import load_text_encoder

    return encoder_similarity(load_text_encoder("minilm", device="cpu"))


def heads(lexicon: Lexicon, word: str) -> list[str]:
    return [s.head for s in lexicon.db.synsets(word)]


def test_missing_database_is_a_typed_error_naming_the_fix(tmp_path):
    with pytest.raises(LexiconError) as exc:
        wordnet(tmp_path)
    assert isinstance(exc.value, TrackRef3DError)
    assert str(tmp_path) in str(exc.value) and "wordnet-base" in str(exc.value) and "--lexicon none" in str(exc.value)
    with pytest.raises(ConfigError, match="unknown lexicon"):
        load_lexicon("verbnet")
    assert load_lexicon("none") is None


def test_malformed_data_file_names_the_file(tmp_path):
    db = require_wordnet()
    for name in ("index.noun", "noun.exc"):
        (tmp_path / name).write_bytes((db.root / name).read_bytes())
    (tmp_path / "lexnames").write_text("06\tnoun.artifact\t2\n")
    (tmp_path / "data.noun").write_text("garbage\n")
    broken = type(db)(tmp_path)
    with pytest.raises(LexiconError, match="data.noun offset"):
        broken.synset(db.index["bottle"][0])


def test_morphy_plurals_and_exceptions(lexicon):
    db = lexicon.db
    assert db.base_forms("mice") == ["mouse"]
    assert db.base_forms("boxes") == ["box"]
    assert db.base_forms("coffee mugs") == ["coffee mug"]
    assert db.base_forms("glasses")[:1] == ["glasses"]  # WordNet lists "glasses" (spectacles) itself
    assert db.plurals("mouse") == ["mice"]
    assert db.plurals("box") == ["boxes"]
    assert db.plurals("cherry") == ["cherries"]
    assert db.plurals("bottle") == ["bottles"]
    assert db.plurals("coffee mug") == ["coffee mugs"]


def test_synsets_hypernyms_and_lexnames(lexicon):
    db = lexicon.db
    bottle = db.synsets("bottle")[0]
    assert bottle.lexname == "noun.artifact" and "vessel" in bottle.gloss
    up = [db.synset(o).head for o in lexicon.ancestors(bottle.offset)]
    assert {"vessel", "container", "artifact", "object", "entity"} <= set(up)
    assert db.depth(db.index["entity"][0]) == 0
    assert db.synset(bottle.hypernyms[0]).head == "vessel"
    assert "tin can" in db.synsets("can")[0].lemmas


def test_sense_selection_prefers_the_tabletop_object(lexicon, similarity):
    # WordNet's first senses: plate -> home plate, banana -> banana tree, mug -> mugful (not physical)
    plate = lexicon.sense("plate", {"plate": 20, "tableware": 3, "dinner plate": 2}, similarity, context=["mug", "bowl"])
    assert "dish on which food is served" in plate.gloss and "tableware" in plate.hypernyms
    banana = lexicon.sense("banana", {"banana": 30, "fruit": 5}, similarity)
    assert banana.lexname == "noun.food"
    mug = lexicon.sense("mug", None, similarity)
    assert mug.name == "mug.n.04" and mug.hypernyms[:2] == ("drinking vessel", "vessel")
    assert lexicon.sense("wine glass", None, similarity).lexname == "noun.artifact"  # its head noun's senses
    assert lexicon.sense("quickly", None, similarity) is None  # no physical noun sense
    assert lexicon.sense("person", None, similarity).name == "person.n.01"  # a top synset under physical entity
    assert lexicon.sense("traffic light", None, similarity).name == "light.n.02"  # WordNet's is a signal: its head noun's


def test_sense_words(lexicon):
    bottle = lexicon.sense("bottle")
    assert bottle.synonyms == ()
    assert bottle.hypernyms == ("vessel", "container")  # instrumentality (WordNet depth 5) is too generic
    assert bottle.generic == ("object",)
    assert bottle.plurals == ("bottles",)
    assert bottle.texts == ("vessel", "container", "bottles")
    assert bottle.heads == ("vessel", "container", "object")
    can = lexicon.sense("can")
    assert {"tin", "tin can"} <= set(can.synonyms)


def test_relations(lexicon):
    bottle = lexicon.sense("bottle").offset
    assert lexicon.relation("bottles", bottle) == "synonym"
    assert lexicon.relation("container", bottle) == "hypernym"
    assert lexicon.relation("wine bottle", bottle) == "hyponym"
    assert lexicon.relation("plastic bottle", bottle) == "hyponym"  # a compound WordNet lacks: its head noun
    assert lexicon.relation("plastic vase", bottle) is None
    assert lexicon.relation("vase", bottle) is None  # a confusion, not a relation
    assert lexicon.relation("entity", bottle) is None  # too generic to name anything
    assert lexicon.relation("", bottle) is None


def test_halves_split_the_words_deterministically(lexicon):
    train = Lexicon(LexiconConfig(split="train-half"), db=lexicon.db)
    test = Lexicon(LexiconConfig(split="test-half"), db=lexicon.db)
    for label in ("mug", "bowl", "plate", "bottle", "can", "book", "apple", "orange"):
        whole, a, b = lexicon.sense(label), train.sense(label), test.sense(label)
        for field in ("synonyms", "hypernyms", "generic", "plurals"):
            x, y = set(getattr(a, field)), set(getattr(b, field))
            assert not x & y and x | y == set(getattr(whole, field)), (label, field)
    with pytest.raises(ConfigError, match="split"):
        LexiconConfig(split="odd")


def test_closest_trained_words(lexicon):
    trained = ["bottle", "mug", "plate", "box", "apple", "red", "left"]
    assert lexicon.closest_trained("bottles", trained) == ["bottle"]
    assert lexicon.closest_trained("vessel", trained) == ["bottle", "mug"]  # a hypernym names what is under it
    assert lexicon.closest_trained("carton", trained) == ["box"]  # a hyponym backs off to its nearest hypernym
    assert lexicon.closest_trained("quickly", trained) == []


def test_backoff_variants_replace_only_unknown_words(lexicon):
    backoff = LexicalBackoff(lexicon, ["bottle", "the red mug", "the mug left of the bottle", "edible fruit", "apple"])
    assert backoff.variants("the red mug") == ["the red mug"]
    vessel = "the vessel left of the bottle"
    assert backoff.variants(vessel) == [vessel, "the bottle left of the bottle", "the mug left of the bottle"]
    assert backoff.variants("the produce") == ["the produce", "the apple", "the edible fruit"]  # trained terms alphabetically
    assert backoff.variants("the quickest one") == ["the quickest one"]
