"""Trajectory-aware Semantic Consensus: clustering, voting, keyframes, aliases, colours, descriptions,
run_consensus with its ablation switches, and bad input."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence

import numpy as np
import pytest
import torch

from trackref3d.consensus import (
    ABSTAIN,
    CaptionerDescriber,
    Consensus,
    ConsensusConfig,
    GeometryDescriber,
    Subject,
    embed_labels,
    identity_clusters,
    normalize_label,
    run_consensus,
    select_aliases,
    select_keyframe,
    synonym_clusters,
    visibility_scores,
    vote,
)
from trackref3d.consensus.aliases import TrackLabels, scene_aliases
from trackref3d.consensus.clustering import average_linkage_groups
from trackref3d.errors import ConfigError
from trackref3d.language.colors import BASIC_PALETTE as PALETTE
from trackref3d.language.colors import ColorNamer, basic_term
from trackref3d.language.predicates import Layout, Thresholds
from trackref3d.language.referring import ObjectFacts, referring_records
from trackref3d.perception.records import ViewDetections
from trackref3d.tracking.records import UNTRACKED, TrackSet

# -- a text encoder whose embeddings the test controls -------------------------------------------


class FakeEncoder:
    """Sentence embeddings from a table (label -> vector), unit-normalised; any other label gets its own
    basis vector, orthogonal to everything else (cosine 0)."""

    name = "fake"

    def __init__(self, vectors: Mapping[str, Sequence[float] | np.ndarray] | None = None, dim: int = 64):
        self.dim = dim
        self.vectors = {k: np.pad(np.asarray(v, float), (0, dim - len(v))) for k, v in (vectors or {}).items()}
        self.calls = 0
        self._next = max((len(v) for v in (vectors or {}).values()), default=0)

    def encode_sentences(self, texts):
        self.calls += 1
        out = []
        for t in texts:
            if t not in self.vectors:
                v = np.zeros(self.dim)
                v[self._next] = 1.0
                self._next += 1
                self.vectors[t] = v
            out.append(self.vectors[t] / np.linalg.norm(self.vectors[t]))
        return torch.tensor(np.asarray(out).reshape(-1, self.dim), dtype=torch.float32)

    def encode_words(self, texts):  # pragma: no cover - the protocol's other half, unused by the consensus
        raise NotImplementedError


def gram_vectors(names: list[str], cos: np.ndarray) -> dict[str, np.ndarray]:
    """Vectors whose pairwise cosines are ``cos`` (a positive definite matrix with unit diagonal)."""
    chol = np.linalg.cholesky(np.asarray(cos, float))
    return {n: chol[i] for i, n in enumerate(names)}


def pair(c: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([1.0, 0.0]), np.array([c, math.sqrt(1 - c * c)])


@pytest.fixture(scope="module")
def minilm():
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from trackref3d.perception import load_text_encoder

    return load_text_encoder("minilm")


# -- synonym clustering ------------------------------------------------------------------------


def test_clustering_threshold_is_strict_at_tau_sem():
    a, b = pair(0.86)
    c, d = pair(0.84)
    enc = FakeEncoder({"above": a, "above2": b})
    phi = synonym_clusters(["above", "above2"], enc)
    assert phi["above"] == phi["above2"] == "above"  # cosine 0.86 > 0.85 merges
    enc = FakeEncoder({"below": c, "below2": d})
    phi = synonym_clusters(["below", "below2"], enc)
    assert phi == {"below": "below", "below2": "below2"}  # 0.84 does not
    assert synonym_clusters(["below", "below2"], FakeEncoder({"below": c, "below2": d}), tau_sem=0.8)["below2"] == "below"


def test_clustering_uses_average_linkage():
    # a-b 0.95, b-c 0.87, a-c 0.75: single linkage would chain all three; average linkage keeps c apart
    # (its mean distance to {a, b} is (0.25 + 0.13) / 2 = 0.19 > 0.15).
    cos = np.array([[1, 0.95, 0.75], [0.95, 1, 0.87], [0.75, 0.87, 1]])
    enc = FakeEncoder(gram_vectors(["aa", "bb", "cc"], cos))
    phi = synonym_clusters(["aa", "bb", "cc"], enc)
    assert phi == {"aa": "aa", "bb": "aa", "cc": "cc"}


def _reference_average_linkage(dist: np.ndarray, threshold: float) -> list[frozenset[int]]:
    """Textbook average linkage: merge the closest pair of clusters (mean pairwise distance) while it
    is below ``threshold``; ties go to the pair of lowest indices."""
    clusters = [frozenset([i]) for i in range(len(dist))]
    while len(clusters) > 1:
        best = min(
            (
                (float(np.mean([dist[a, b] for a in p for b in q])), i, j)
                for i, p in enumerate(clusters)
                for j, q in enumerate(clusters)
                if i < j
            )
        )
        if best[0] >= threshold:
            break
        _, i, j = best
        clusters = [c for k, c in enumerate(clusters) if k not in (i, j)] + [clusters[i] | clusters[j]]
    return sorted(clusters, key=min)


def test_average_linkage_groups_agree_with_the_textbook_algorithm():
    rng = np.random.default_rng(0)
    for trial in range(200):
        n = int(rng.integers(1, 12))
        e = rng.normal(size=(n, 4))
        e /= np.linalg.norm(e, axis=1, keepdims=True)
        dist = np.clip(1.0 - e @ e.T, 0.0, 2.0)
        np.fill_diagonal(dist, 0.0)
        threshold = float(rng.choice([0.1, 0.4, 0.8, 1.2]))
        ids = average_linkage_groups(dist, threshold)
        got = sorted((frozenset(np.flatnonzero(ids == k).tolist()) for k in set(ids.tolist())), key=min)
        assert got == _reference_average_linkage(dist, threshold), (trial, n, threshold)
        assert ids.tolist()[:1] in ([], [0])  # ids by first appearance
    # at the threshold itself: no merge
    dist = np.array([[0.0, 0.3], [0.3, 0.0]])
    assert average_linkage_groups(dist, 0.3).tolist() == [0, 1] and average_linkage_groups(dist, 0.30001).tolist() == [0, 0]


def test_clustering_real_minilm_pairs(minilm):
    # ENV-NOTES: mug/coffee mug 0.886, mug/mugs 0.886, bowl/bowls 0.887 merge; cup/coffee cup 0.817,
    # cup/mug 0.707 and mug/container 0.343 do not.
    for a, b, merged in [
        ("mug", "coffee mug", True),
        ("mug", "mugs", True),
        ("bowl", "bowls", True),
        ("cup", "coffee cup", False),
        ("cup", "mug", False),
        ("mug", "container", False),
    ]:
        phi = synonym_clusters([a, b], minilm)
        assert (phi[a] == phi[b]) is merged, (a, b)
        assert phi[a] == a  # the shorter form names the cluster
    emb = embed_labels(["mug", "coffee mug", "cup", "coffee cup"], minilm)
    assert float(emb["mug"] @ emb["coffee mug"]) == pytest.approx(0.886, abs=0.005)
    assert float(emb["cup"] @ emb["coffee cup"]) == pytest.approx(0.817, abs=0.005)


def test_cluster_name_is_the_shortest_form_with_deterministic_ties():
    v = {"mug": [1, 0], "mugs": [1, 0.1], "coffee mug": [1, 0.2]}
    assert set(synonym_clusters(["coffee mug", "mugs", "mug"], FakeEncoder(v)).values()) == {"mug"}
    same = {"cup": [1, 0], "mug": [1, 0.05]}  # one cluster, names of equal length
    assert set(synonym_clusters(["mug", "cup"], FakeEncoder(same)).values()) == {"cup"}  # alphabetical
    assert set(synonym_clusters(["mug", "mug", "cup"], FakeEncoder(same)).values()) == {"mug"}  # more frequent first
    assert set(synonym_clusters(["mug", "cup"], FakeEncoder(same), counts={"mug": 5, "cup": 1}).values()) == {"mug"}


def test_clustering_normalises_and_handles_edge_cases():
    v = {"coffee mug": [1, 0], "mug": [1, 0.1]}
    phi = synonym_clusters(["  Coffee   MUG ", "Mug", "mug", "", "   "], FakeEncoder(v))
    assert phi == {"  Coffee   MUG ": "mug", "Mug": "mug", "mug": "mug", "": ABSTAIN, "   ": ABSTAIN}
    assert normalize_label("  Coffee \t MUG ") == "coffee mug"
    assert synonym_clusters(["Bowl"], FakeEncoder()) == {"Bowl": "bowl"}  # one label: no clustering needed
    enc = FakeEncoder()
    assert synonym_clusters(["", " "], enc) == {"": "", " ": ""} and enc.calls == 0  # empty labels are never embedded
    assert synonym_clusters([], FakeEncoder()) == {}
    assert identity_clusters(["Mugs ", ""]) == {"Mugs ": "mugs", "": ""}


def test_clustering_is_independent_of_input_order():
    names = ["a1", "a2", "a3", "b1", "b2"]
    cos = np.eye(5)
    cos[0, 1] = cos[1, 0] = 0.9
    cos[1, 2] = cos[2, 1] = 0.88
    cos[0, 2] = cos[2, 0] = 0.86
    cos[3, 4] = cos[4, 3] = 0.95
    vectors = gram_vectors(names, cos)
    first = synonym_clusters(names, FakeEncoder(vectors))
    assert synonym_clusters(names[::-1], FakeEncoder(vectors)) == first
    assert first == {"a1": "a1", "a2": "a1", "a3": "a1", "b1": "b1", "b2": "b1"}


@pytest.mark.parametrize("tau", [0, -0.1, 1.5, "0.85", True])
def test_clustering_rejects_bad_tau(tau):
    with pytest.raises(ConfigError, match="tau_sem"):
        synonym_clusters(["a", "b"], FakeEncoder(), tau_sem=tau)


# -- trajectory voting -------------------------------------------------------------------------


def test_vote_majority_agreement_and_histograms():
    phi = {"mug": "mug", "mugs": "mug", "cup": "cup", "": ""}
    v = vote(["mug", "mugs", "cup", "mug", ""], [0.9, 0.8, 0.7, 0.6, 0.5], phi)
    assert v.winner == "mug"
    assert v.agreement == pytest.approx(3 / 5)  # the abstaining mask counts in the track's size
    assert v.score == pytest.approx(0.9 + 0.8 + 0.6)
    assert v.label_histogram == {"mug": 2, "": 1, "cup": 1, "mugs": 1}
    assert list(v.cluster_histogram.items()) == [("mug", 3), ("cup", 1)]


def test_vote_ties_by_summed_score_then_deterministically():
    phi = {"mug": "mug", "cup": "cup", "bowl": "bowl"}
    assert vote(["mug", "cup", "mug", "cup"], [0.2, 0.9, 0.3, 0.1], phi).winner == "cup"  # 1.0 > 0.5
    assert vote(["cup", "mug", "cup", "mug"], [0.2, 0.9, 0.3, 0.1], phi).winner == "mug"
    assert vote(["bowl", "mug"], [0.5, 0.5], phi).winner == "mug"  # equal counts and scores: the shorter name
    assert vote(["mug", "cup"], [0.5, 0.5], phi).winner == "cup"  # then alphabetical
    assert vote(["cup", "mug"], [0.5, 0.5], phi).winner == "cup"  # whatever the order


def test_vote_all_abstain_and_bad_input():
    v = vote(["", " "], [0.5, 0.5], {"": "", " ": ""})
    assert (v.winner, v.agreement, v.cluster_histogram) == ("", 0.0, {})
    assert vote([], [], {}).winner == ""
    with pytest.raises(ValueError, match="labels but"):
        vote(["a"], [0.1, 0.2], {})
    with pytest.raises(ValueError, match="finite"):
        vote(["a"], [float("nan")], {})


# -- keyframes ---------------------------------------------------------------------------------

AREAS = [100, 400, 2500, 10000, 90000]  # sqrt: 10, 20, 50, 100, 300; the median is 2500 (sqrt 50)


def test_visibility_scores_against_hand_computed_values():
    # v_t = A_t exp(-(sqrt A_t - 50)^2 / (2 * 100^2)): 100 e^-0.08, 400 e^-0.045, 2500, 10000 e^-0.125, 90000 e^-3.125
    expected = [92.3116346, 382.3989929, 2500.0, 8824.9690265, 3954.3240261]
    np.testing.assert_allclose(visibility_scores(AREAS, 100.0), expected, rtol=1e-6)
    # sigma = 20: 2 sigma^2 = 800: 100 e^-2, 400 e^-1.125, 2500, 10000 e^-3.125, 90000 e^-78.125
    np.testing.assert_allclose(visibility_scores(AREAS, 20.0)[:4], [13.5335283, 129.8609869, 2500.0, 439.3693362], rtol=1e-6)


@pytest.mark.parametrize(
    "strategy, sigma, index",
    [("weighted", 100.0, 3), ("weighted", 20.0, 2), ("max", 100.0, 4), ("min", 100.0, 0), ("median", 100.0, 2)],
)
def test_keyframe_strategies(strategy, sigma, index):
    assert select_keyframe(AREAS, strategy, sigma=sigma) == index


def test_keyframe_ties_zero_areas_and_random():
    assert select_keyframe([400, 400, 100], "max") == 0
    assert select_keyframe([400, 400, 400], "weighted") == 0
    assert select_keyframe([100, 900, 1600, 2500], "median") == 1  # median 1250: 900 and 1600 tie, the earlier wins
    assert select_keyframe([0, 50, 10], "min") == 2  # empty masks are skipped
    assert select_keyframe([0, 0], "max") == 0  # unless all are empty
    picks = [select_keyframe([0, 10, 20, 30], "random", rng=s) for s in range(40)]
    assert set(picks) == {1, 2, 3}
    assert picks == [select_keyframe([0, 10, 20, 30], "random", rng=s) for s in range(40)]  # seeded


def test_keyframe_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        select_keyframe([])
    with pytest.raises(ValueError, match=">= 0"):
        select_keyframe([10, -1])
    with pytest.raises(ConfigError, match="strategy"):
        select_keyframe([10], "best")
    with pytest.raises(ConfigError, match="sigma"):
        visibility_scores([10], 0.0)


# -- aliases -----------------------------------------------------------------------------------


def alias_embeddings() -> dict[str, np.ndarray]:
    names = ["mug", "coffee mug", "mugs", "cup", "container"]
    cos = np.eye(5)
    for (i, j), c in {
        (0, 1): 0.88,
        (0, 2): 0.88,
        (0, 3): 0.71,
        (0, 4): 0.34,
        (1, 2): 0.8,
        (1, 3): 0.6,
        (2, 3): 0.6,
        (1, 4): 0.3,
        (2, 4): 0.3,
        (3, 4): 0.35,
    }.items():
        cos[i, j] = cos[j, i] = c
    return {n: v / np.linalg.norm(v) for n, v in gram_vectors(names, cos).items()}


PHI = {"mug": "mug", "Mug": "mug", "coffee mug": "mug", "mugs": "mug", "cup": "cup", "container": "container"}


def test_aliases_support_similarity_and_other_tracks():
    emb = alias_embeddings()
    hist = {"mug": 10, "Mug": 2, "coffee mug": 4, "container": 3, "mugs": 1, "cup": 3}  # 23 masks
    got = select_aliases(hist, "mug", PHI, emb)
    assert got == ("coffee mug", "cup")  # mugs: 1 view; container: cosine 0.34; "Mug" is the canonical label
    assert select_aliases(hist, "mug", PHI, emb, other_canonicals=["cup"]) == ("coffee mug",)
    assert select_aliases(hist, "mug", PHI, emb, other_canonicals=["mug", "mug"]) == ("coffee mug", "cup")
    assert select_aliases(hist, "mug", PHI, emb, min_share=0.15) == ("coffee mug",)  # cup: 3/23 = 0.13
    assert select_aliases(hist, "mug", PHI, emb, min_similarity=0.3) == ("coffee mug", "cup", "container")  # support, then cosine
    assert select_aliases(hist, "", PHI, emb) == ()


def test_aliases_count_cluster_names_and_block_other_tracks_synonyms():
    emb = alias_embeddings()
    phi = {"mug": "mug", "coffee mug": "coffee mug", "mugs": "coffee mug", "cup": "cup"}
    # "coffee mug" is the name of a cluster holding "mugs": its support is 2 + 2
    assert select_aliases({"mug": 8, "coffee mug": 2, "mugs": 2}, "mug", phi, emb) == ("coffee mug", "mugs")
    # a raw label whose cluster is another track's canonical label is that track's synonym
    assert select_aliases({"cup": 8, "mugs": 3}, "cup", phi, emb, other_canonicals=["coffee mug"]) == ()


def test_scene_aliases_drop_names_shared_by_different_identities():
    names = ["apple", "banana", "fruit"]
    cos = np.array([[1, 0.5, 0.7], [0.5, 1, 0.7], [0.7, 0.7, 1]])
    emb = {n: v / np.linalg.norm(v) for n, v in gram_vectors(names, cos).items()}
    phi = {n: n for n in names}
    tracks = {1: TrackLabels({"apple": 8, "fruit": 3}, "apple"), 2: TrackLabels({"banana": 8, "fruit": 3}, "banana")}
    assert scene_aliases(tracks, phi, emb) == {1: (), 2: ()}
    tracks = {1: TrackLabels({"apple": 8, "fruit": 3}, "apple"), 2: TrackLabels({"apple": 8, "fruit": 2}, "apple")}
    assert scene_aliases(tracks, phi, emb) == {1: ("fruit",), 2: ("fruit",)}


# -- descriptions ------------------------------------------------------------------------------

SCENE = [  # id, label, colour, centroid, extent: two mugs, a bowl, a bottle, an apple
    (1, "mug", "red", (-0.30, -0.15, 0.05), (0.12, 0.08, 0.10)),
    (2, "mug", "blue", (0.25, -0.05, 0.045), (0.10, 0.08, 0.09)),
    (3, "bowl", "green", (-0.05, 0.12, 0.03), (0.16, 0.16, 0.06)),
    (4, "bottle", "white", (0.05, -0.10, 0.12), (0.07, 0.07, 0.24)),
    (5, "apple", "red", (-0.15, -0.22, 0.04), (0.08, 0.08, 0.08)),
]


def painted_subjects(geometry: bool = True, with_image: bool = True) -> list[Subject]:
    """Subjects whose keyframe image shows each track as a square of its palette colour."""
    out = []
    for tid, label, colour, centroid, extent in SCENE:
        image = np.full((24, 24, 3), 128, np.uint8)
        mask = np.zeros((24, 24), bool)
        mask[4:16, 6:18] = True
        image[mask] = (np.asarray(PALETTE[colour]) * 0.85 * 255).astype(np.uint8)
        out.append(
            Subject(
                tid,
                label,
                f"{tid:04d}",
                mask,
                image if with_image else None,
                centroid if geometry else None,
                extent if geometry else None,
            )
        )
    return out


TABLE = (1.0, 0.7)


def test_geometry_descriptions_are_true_unique_and_many():
    got = GeometryDescriber(table_extent=TABLE).describe(painted_subjects())
    facts = [ObjectFacts(t, lab, col, c, e) for t, lab, col, c, e in SCENE]
    records = referring_records(facts, max_per_object=64, table_extent=TABLE)
    lay = Layout(facts, TABLE, Thresholds())
    owner: dict[str, int] = {}
    for tid, texts in got.items():
        assert len(texts) >= 8, (tid, texts)
        assert texts == sorted(texts, key=lambda t: (len(t.split()), len(t), t))  # short to long
        label = dict((t, lab) for t, lab, *_ in SCENE)[tid]
        assert label not in texts  # the canonical label is not repeated
        meaning = {r.text: r for r in records[tid]}
        for text in texts:
            assert text not in owner, f"{text!r} describes tracks {owner.get(text)} and {tid}"
            owner[text] = tid
            assert lay.is_unique(tid, meaning[text].clauses), text  # true of this track and of no other
    assert "the red mug" in got[1] and "the blue mug" in got[2]  # colours read from the keyframe pixels
    assert any("left" in t for t in got[1]) and any("table" in t for t in got[4])


def test_descriptions_without_geometry_are_attributes_only():
    got = GeometryDescriber(table_extent=TABLE).describe(painted_subjects(geometry=False))
    spatial = ("left", "right", "front", "behind", "next", "table", "between", "larger", "taller", "closest", "est ")
    for texts in got.values():
        assert not [t for t in texts if any(w in t for w in spatial)], texts
    assert "the red mug" in got[1] and "the bowl" in got[3] and "the white object" in got[4]
    assert not any("red object" in t for t in got[1] + got[5])  # two red tracks
    no_image = GeometryDescriber().describe(painted_subjects(geometry=False, with_image=False))
    assert no_image[1] == [] and "the bowl" in no_image[3]  # without colours the two mugs cannot be told apart


def test_attribute_descriptions_of_many_tracks_match_the_engine_on_all_of_them():
    # The describer runs the engine on two tracks per (label, colour); the result must be the engine's on all.
    rng = np.random.default_rng(0)
    combos = [("mug", "red"), ("mug", "blue"), ("bowl", "green"), ("cup", "white"), ("vase", "teal"), ("book", "black")]
    picks = [combos[i] for i in rng.integers(0, 3, 20)] + combos[3:]  # many mugs and bowls, one cup, vase and book
    subjects, facts = [], []
    for tid, (label, colour) in enumerate(picks):
        image = np.full((8, 8, 3), (np.asarray(PALETTE[colour]) * 0.9 * 255).astype(np.uint8), np.uint8)
        subjects.append(Subject(tid, label, "v", np.ones((8, 8), bool), image))
        facts.append(ObjectFacts(tid, label, colour, (0, 0, 0), (0, 0, 0)))
    got = GeometryDescriber().describe(subjects)
    records = referring_records(facts, max_per_object=64)
    for tid, (label, _) in enumerate(picks):
        expected = [r.text for r in records[tid] if r.kind in ("category", "color")]
        assert got[tid] == sorted(set(expected) - {label}, key=lambda t: (len(t.split()), len(t), t)), tid
    assert got[len(picks) - 1] and "the black object" in got[len(picks) - 1]


def test_tracks_without_geometry_or_colour_block_descriptions_they_could_match():
    subjects = painted_subjects()
    flat_mug = Subject(9, "mug", "0009", None, None)  # a third mug: no geometry, no colour
    got = GeometryDescriber(table_extent=TABLE).describe(subjects + [flat_mug])
    assert got[9] == []  # "the mug" is not unique
    for tid in (1, 2):
        assert got[tid] == [], got[tid]  # the flat mug might be any mug anywhere, of any colour
    assert got[3] and not [t for t in got[3] if "mug" in t]  # it might be "the red mug" the bowl is next to
    assert not [t for t in got[4] if "object" in t and ("tallest" in t or "white" in t)]


def test_captioner_describer_orders_dedups_and_drops_the_label():
    class FakeCaptioner:
        def __init__(self):
            self.contexts = []

        def describe(self, image, mask, context=None):
            self.contexts.append(context)
            return ["mug", "a red mug on the table", "A red mug", "a red mug", "", "  the mug  "]

    cap = FakeCaptioner()
    subjects = painted_subjects()[:2] + [Subject(7, "cup", "0007", None, None)]
    got = CaptionerDescriber(cap).describe(subjects)
    assert got[1] == ["the mug", "A red mug", "a red mug on the table"]
    assert got[7] == [] and cap.contexts == ["mug", "mug"]
    assert CaptionerDescriber(cap, max_per_track=1).describe(subjects[:1]) == {1: ["the mug"]}
    with pytest.raises(TypeError, match="Captioner"):
        CaptionerDescriber(object())


# -- run_consensus on hand-made detections -----------------------------------------------------

H, W = 12, 16


def view(vid: str, labels: list[str], areas: list[int], scores: list[float] | None = None, masks: bool = True):
    """Detections whose i-th mask is a block of ``areas[i]`` pixels in its own rows."""
    n = len(labels)
    arr = np.zeros((n, H, W), bool)
    for i, a in enumerate(areas):
        arr[i].reshape(-1)[i * 40 : i * 40 + a] = True
    boxes = np.array([[0, 0, W, H]] * n, np.float32).reshape(-1, 4)
    d = ViewDetections(vid, (H, W), boxes, tuple(labels), np.asarray(scores or [0.5] * n, np.float32))
    return d.with_masks(arr) if masks else d


def two_object_scene():
    """Views 0-5, track 0 (a mug, often called otherwise) and track 1 (a bowl), view 3 empty."""
    dets = {
        "0": view("0", ["mug", "bowl"], [10, 20]),
        "1": view("1", ["Mugs", "bowls"], [30, 20], [0.9, 0.5]),
        "2": view("2", ["cup", "bowl"], [12, 20]),
        "3": ViewDetections.empty("3", (H, W)),
        "4": view("4", ["mug", ""], [14, 25]),
        "5": view("5", ["coffee mug", "bowl"], [16, 20]),
    }
    assignment = {v: np.arange(len(d), dtype=np.int64) for v, d in dets.items()}
    tracks = TrackSet.from_assignment(list(dets), assignment, "oracle")
    return tracks, dets


def encoder_for_scene() -> FakeEncoder:
    vectors: dict[str, list[float]] = {
        "mug": [1, 0, 0],
        "mugs": [1, 0.1, 0],
        "coffee mug": [1, 0.3, 0],
        "cup": [0.7, 0.7, 0],
        "bowl": [0, 0, 1],
        "bowls": [0, 0.1, 1],
    }
    return FakeEncoder(vectors)


def test_run_consensus_full():
    tracks, dets = two_object_scene()
    cons = run_consensus(tracks, dets, encoder=encoder_for_scene(), config=ConsensusConfig(descriptions=False))
    assert isinstance(cons, Consensus)
    assert cons.clusters == {
        "": "",
        "Mugs": "mug",
        "bowl": "bowl",
        "bowls": "bowl",
        "coffee mug": "mug",
        "cup": "cup",
        "mug": "mug",
    }
    mug, bowl = cons.tracks[0], cons.tracks[1]
    assert (mug.canonical_label, mug.agreement, mug.n_views) == ("mug", 0.8, 5)
    assert mug.cluster_histogram == {"mug": 4, "cup": 1}
    assert mug.label_histogram == {"Mugs": 1, "coffee mug": 1, "cup": 1, "mug": 2}
    assert mug.score == pytest.approx(0.5 + 0.9 + 0.5 + 0.5)
    assert mug.keyframe_view == "1"  # the largest mask: sigma = 100 px dwarfs these sizes
    assert (bowl.canonical_label, bowl.agreement) == ("bowl", 0.8)
    assert [(m.view_id, m.det_id) for m in cons.masks] == [(v, d) for v in "01245" for d in (0, 1)]
    assert {m.canonical_label for m in cons.masks if m.track_id == 0} == {"mug"}
    empty = next(m for m in cons.masks if m.raw_label == "")
    assert (empty.cluster_label, empty.canonical_label) == ("", "bowl")  # the empty label abstains, then inherits
    assert cons.config["tau_sem"] == 0.85 and cons.config["tracker"] == "oracle" and cons.config["encoder"] == "fake"


def test_ablation_switches():
    tracks, dets = two_object_scene()
    enc = encoder_for_scene()
    off = dict(descriptions=False)
    no_vote = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(voting=False, **off))
    assert [m.canonical_label for m in no_vote.masks if m.track_id == 0] == ["mug", "mug", "cup", "mug", "mug"]
    assert no_vote.tracks[0].canonical_label == "mug"  # the track-level label is still the vote's winner
    assert next(m for m in no_vote.masks if m.raw_label == "").canonical_label == ""
    no_cluster = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(clustering=False, **off))
    assert no_cluster.clusters["Mugs"] == "mugs" and no_cluster.tracks[0].canonical_label == "mug"
    assert no_cluster.tracks[0].agreement == pytest.approx(2 / 5)
    raw = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(clustering=False, voting=False, **off))
    assert [m.canonical_label for m in raw.masks] == [normalize_label(m.raw_label) for m in raw.masks]
    single = run_consensus(TrackSet.singletons(list(dets), dets), dets, encoder=enc, config=ConsensusConfig(**off))
    assert len(single.tracks) == 10 and single.config["tracker"] == "none"
    assert all(t.agreement in (0.0, 1.0) and t.n_views == 1 for t in single.tracks.values())
    views = {
        s: run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(keyframe=s, **off)).tracks[0].keyframe_view
        for s in ("max", "min", "median", "weighted")
    }
    assert views == {"max": "1", "min": "0", "median": "4", "weighted": "1"}  # areas 10, 30, 12, 14, 16
    r1 = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(keyframe="random", seed=3, **off))
    r2 = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(keyframe="random", seed=3, **off))
    assert [t.keyframe_view for t in r1.tracks.values()] == [t.keyframe_view for t in r2.tracks.values()]
    with_aliases = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(alias_min_views=1, **off))
    assert "coffee mug" in with_aliases.tracks[0].aliases
    no_alias = run_consensus(tracks, dets, encoder=enc, config=ConsensusConfig(alias_min_views=1, aliases=False, **off))
    assert all(t.aliases == () for t in no_alias.tracks.values())


def test_descriptions_and_images():
    tracks, dets = two_object_scene()
    seen = []

    def images(vid):
        seen.append(vid)
        return np.full((H, W, 3), 200, np.uint8)

    cons = run_consensus(tracks, dets, encoder=encoder_for_scene(), images=images)
    assert cons.config["describer"] == "geometry"
    assert cons.tracks[0].descriptions == ("the mug", "white mug", "the white mug")  # both tracks are white
    assert sorted(seen) == ["1", "4"]  # only keyframes are read, each once

    def broken(vid):
        raise AssertionError("images must not be read when descriptions are off")

    off = run_consensus(tracks, dets, encoder=encoder_for_scene(), images=broken, config=ConsensusConfig(descriptions=False))
    assert all(t.descriptions == () for t in off.tracks.values())
    with pytest.raises(ValueError, match="image of view"):
        run_consensus(tracks, dets, encoder=encoder_for_scene(), images=lambda v: np.zeros((5, 5, 3), np.uint8))


def test_tracks_seen_once_are_not_described():
    # A false positive seen in one view (track 2, "bottle") is labelled but neither described nor a fact of
    # the others' descriptions, unless describe_min_views allows it or nothing is tracked.
    tracks, two = two_object_scene()
    dets = {**two, "2": view("2", ["cup", "bowl", "bottle"], [12, 20, 18])}
    assignment = {v: np.arange(len(d), dtype=np.int64) for v, d in dets.items()}
    with_fp = TrackSet.from_assignment(list(dets), assignment, "oracle")

    def images(vid):
        return np.full((H, W, 3), (200, 20, 20) if vid == "2" else (200, 200, 200), np.uint8)

    enc = encoder_for_scene()
    plain = run_consensus(tracks, two, encoder=enc, images=images)
    cons = run_consensus(with_fp, dets, encoder=enc, images=images)
    assert cons.tracks[2].n_views == 1 and cons.tracks[2].descriptions == ()
    assert [m.canonical_label for m in cons.masks if m.track_id == 2] == ["bottle"]
    assert {t: cons.tracks[t].descriptions for t in (0, 1)} == {t: plain.tracks[t].descriptions for t in (0, 1)}
    everyone = run_consensus(with_fp, dets, encoder=enc, images=images, config=ConsensusConfig(describe_min_views=1))
    assert "the red bottle" in everyone.tracks[2].descriptions
    single = run_consensus(TrackSet.singletons(list(dets), dets), dets, encoder=enc, images=images)
    assert any(t.descriptions for t in single.tracks.values())  # the no-tracking ablation describes its one-mask tracks
    with pytest.raises(ConfigError, match="describe_min_views"):
        ConsensusConfig(describe_min_views=0)


def test_bad_input():
    enc = FakeEncoder()
    empty = run_consensus(TrackSet.from_assignment([], {}, "oracle"), {}, encoder=enc)
    assert (empty.tracks, empty.masks, empty.clusters) == ({}, [], {}) and enc.calls == 0
    only_empty = {"a": ViewDetections.empty("a", (H, W)), "b": ViewDetections.empty("b", (H, W))}
    assert run_consensus(TrackSet.singletons(["a", "b"], only_empty), only_empty, encoder=enc).tracks == {}
    blank = {"a": view("a", ["", " "], [5, 6]), "b": view("b", [""], [7])}
    ts = TrackSet.from_assignment(["a", "b"], {"a": np.array([0, 1]), "b": np.array([0])}, "oracle")
    cons = run_consensus(ts, blank, encoder=enc)
    assert {t.canonical_label for t in cons.tracks.values()} == {""} and cons.tracks[0].agreement == 0.0
    assert all(t.descriptions == () and t.aliases == () for t in cons.tracks.values())
    untracked = TrackSet.from_assignment(["a", "b"], {"a": np.array([0, UNTRACKED]), "b": np.array([UNTRACKED])}, "x")
    assert [(m.view_id, m.det_id) for m in run_consensus(untracked, blank, encoder=enc).masks] == [("a", 0)]
    no_masks = {"a": view("a", ["mug"], [5], masks=False)}
    nm = run_consensus(
        TrackSet.singletons(["a"], no_masks), no_masks, encoder=enc, images=lambda v: np.zeros((H, W, 3), np.uint8)
    )
    assert nm.tracks[0].keyframe_view == "a" and nm.tracks[0].descriptions == ("the mug", "the object")  # no mask: no colour
    with pytest.raises(ValueError, match="do not match"):
        run_consensus(TrackSet.from_assignment(["a", "b"], {"a": np.array([0, 1])}, "x"), blank, encoder=enc)
    with pytest.raises(ValueError, match="does not list"):
        run_consensus(TrackSet.from_assignment(["a"], {"a": np.array([0, 1])}, "x"), blank, encoder=enc)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"tau_sem": 0}, "tau_sem"),
        ({"sigma": -1}, "sigma"),
        ({"keyframe": "best"}, "keyframe"),
        ({"voting": "yes"}, "voting"),
        ({"alias_min_views": 0}, "alias_min_views"),
        ({"alias_min_share": 2}, "alias_min_share"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        ConsensusConfig(**kwargs)


# -- on a generated SynthRef scene, with simulated detections and ground-truth (oracle) tracks -----


def oracle_tracks(sr, dets):
    """Each detection's ground-truth object (assign_objects); one track per object (ground-truth centre and size
    as centroid and extent), each false positive (or a second detection of an object in a view) its own track."""
    from trackref3d.synth.stats import assign_objects

    next_id, assignment, owner = len(sr.objects) + 1, {}, {}
    for vid in sr.view_ids:
        obj, counts = assign_objects(sr, dets[vid])
        a = np.full(len(obj), UNTRACKED, np.int64)
        for k in sorted(set(obj.tolist()) - {0}):
            rows = np.flatnonzero(obj == k)
            a[rows[np.argmax(counts[rows, k])]] = k
        for i in np.flatnonzero(a == UNTRACKED):
            a[i], next_id = next_id, next_id + 1
        assignment[vid] = a
        owner.update({(vid, i): int(o) for i, o in enumerate(obj)})
    fields = {o.id: {"centroid": o.centroid, "extent": o.size} for o in sr.objects}
    return TrackSet.from_assignment(sr.view_ids, assignment, "oracle", fields), owner


@pytest.fixture(scope="module")
def small_synthref(tmp_path_factory):
    from trackref3d.synth import load_synthref
    from trackref3d.synth.generate import SceneParams, make_scene
    from trackref3d.synth.simulated import SimulatedDetector

    uri = str(tmp_path_factory.mktemp("consensus") / "s0")
    make_scene(uri, SceneParams(seed=0, objects=4, views=16, width=96, height=72))
    sr = load_synthref(uri, load_gaussians=False)
    detector = SimulatedDetector(sr, profile="paper-like", seed=0)
    dets = {v: detector.detect_view(v) for v in sr.view_ids}
    tracks, owner = oracle_tracks(sr, dets)
    tracks.check(dets)
    return sr, dets, tracks, owner


def test_synthref_consensus_repairs_labels(small_synthref, minilm):
    sr, dets, tracks, owner = small_synthref
    category = {o.id: o.category for o in sr.objects}
    raw_labels = {normalize_label(lab) for d in dets.values() for lab in d.labels}

    def accuracy(cons):
        hits = [
            m.canonical_label == (cons.clusters.get(c, c) if (c := category[owner[(m.view_id, m.det_id)]]) in raw_labels else c)
            for m in cons.masks
            if owner[(m.view_id, m.det_id)]
        ]
        return float(np.mean(hits))

    acc = {}
    for name, sw in {"raw": (False, False), "clustering": (True, False), "voting": (False, True), "full": (True, True)}.items():
        cfg = ConsensusConfig(clustering=sw[0], voting=sw[1], descriptions=False)
        acc[name] = accuracy(run_consensus(tracks, dets, encoder=minilm, config=cfg))
    assert acc["raw"] <= acc["clustering"] <= acc["full"] and acc["raw"] < acc["voting"] <= acc["full"], acc
    assert acc["full"] >= acc["raw"] + 0.05, acc  # (the 95% target is measured by benchmarks/consensus_bench.py)

    full = run_consensus(
        tracks, dets, encoder=minilm, images=sr.scene.load_image, describer=GeometryDescriber(table_extent=(0.8, 0.6))
    )
    emb = embed_labels([a for t in full.tracks.values() for a in (*t.aliases, t.canonical_label)], minilm)
    seen: dict[str, int] = {}
    for tid, t in full.tracks.items():
        others = {u.canonical_label for u in full.tracks.values() if u.canonical_label != t.canonical_label}
        for a in t.aliases:  # the alias rules, checked from the outside
            support = max(
                sum(n for raw, n in t.label_histogram.items() if normalize_label(raw) == a), t.cluster_histogram.get(a, 0)
            )
            assert support >= 2 and support >= 0.05 * t.n_views and float(emb[a] @ emb[t.canonical_label]) >= 0.6
            assert a not in others and full.clusters.get(a, a) not in others
        for text in t.descriptions:
            assert text not in seen, f"{text!r} describes tracks {seen.get(text)} and {tid}"
            seen[text] = tid
        if tid <= len(sr.objects):  # an object track: described, in its ground-truth colour
            assert t.descriptions, (tid, t.canonical_label)
    objects = [t for tid, t in full.tracks.items() if tid <= len(sr.objects)]
    assert np.mean([len(t.descriptions) >= 8 for t in objects]) >= 0.5


def test_synthref_colour_naming_on_ground_truth_masks(small_synthref):
    sr = small_synthref[0]
    namer, hits = ColorNamer(), []
    for vid in sr.view_ids:
        inst, image = sr.instance_map(vid), sr.scene.load_image(vid)
        for o in sr.objects:
            if (inst == o.id).sum() >= 20:
                hits.append(basic_term(namer.of_mask(image, inst == o.id) or "") == o.color)
    # measured 59/61 (PaletteColorNamer too): the misses are views that show only a can's metal lid
    assert len(hits) >= 30 and np.mean(hits) >= 0.9, (len(hits), np.mean(hits))


def test_describer_options_are_checked():
    with pytest.raises(ConfigError, match="max_per_track"):
        GeometryDescriber(max_per_track=-1)


def test_geometry_describer_says_the_basic_colour_term_unless_asked_for_modifiers():
    from trackref3d.consensus.describe import Subject
    from trackref3d.language.colors import ColorNamer, default_terms

    namer, terms = ColorNamer(), default_terms()
    light = "light blue"  # a survey colour, lit as the survey showed it
    rgb = np.round(np.asarray(terms[light]) * 255).astype(np.uint8)
    image = np.broadcast_to(rgb, (8, 8, 3)).copy()
    subject = Subject(track_id=1, label="mug", keyframe_view="0000", mask=np.ones((8, 8), bool), image=image)
    assert namer.of_mask(image, subject.mask) == light
    assert GeometryDescriber().color(subject) == light.split()[1]
    assert GeometryDescriber(color_modifiers=True).color(subject) == light
