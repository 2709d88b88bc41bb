"""The WordNet senses the lexicon picks for every SynthRef category and the 80 COCO category names, with
the wrong picks counted.

    .venv/bin/python benchmarks/lexicon_senses.py [--markdown]

Each label is looked up alone (no detector label histogram: the hardest case; in a scene the track's other
labels vote, so a plate track hearing "tableware" gets the dish). SynthRef categories are also looked up
with the other SynthRef categories as the scene context. ``EXPECTED`` below is this benchmark's ground truth
(the senses a person picks for an object on a table or in a COCO photo), data for the report that the
product never reads. Exits 1 when more than ``MAX_WRONG`` picks are wrong.
"""

from __future__ import annotations

import argparse
import os
import sys

#: The 80 COCO detection category names.
COCO = (
    "person",
    "bicycle",
    "car",
    "motorcycle",
    "airplane",
    "bus",
    "train",
    "truck",
    "boat",
    "traffic light",
    "fire hydrant",
    "stop sign",
    "parking meter",
    "bench",
    "bird",
    "cat",
    "dog",
    "horse",
    "sheep",
    "cow",
    "elephant",
    "bear",
    "zebra",
    "giraffe",
    "backpack",
    "umbrella",
    "handbag",
    "tie",
    "suitcase",
    "frisbee",
    "skis",
    "snowboard",
    "sports ball",
    "kite",
    "baseball bat",
    "baseball glove",
    "skateboard",
    "surfboard",
    "tennis racket",
    "bottle",
    "wine glass",
    "cup",
    "fork",
    "knife",
    "spoon",
    "bowl",
    "banana",
    "apple",
    "sandwich",
    "orange",
    "broccoli",
    "carrot",
    "hot dog",
    "pizza",
    "donut",
    "cake",
    "chair",
    "couch",
    "potted plant",
    "bed",
    "dining table",
    "toilet",
    "tv",
    "laptop",
    "mouse",
    "remote",
    "keyboard",
    "cell phone",
    "microwave",
    "oven",
    "toaster",
    "sink",
    "refrigerator",
    "book",
    "clock",
    "vase",
    "scissors",
    "teddy bear",
    "hair drier",
    "toothbrush",
)

#: Acceptable senses per label (WordNet names); a label missing here accepts the synset named after it
#: with sense number 01 (``bottle.n.01``).
EXPECTED = {
    "mug": {"mug.n.04"},
    "bowl": {"bowl.n.03", "bowl.n.01"},
    "plate": {"plate.n.04"},
    "book": {"book.n.02"},
    "ball": {"ball.n.01", "ball.n.03"},
    "banana": {"banana.n.02"},
    "orange": {"orange.n.01"},
    "traffic light": {"light.n.02"},
    "fire hydrant": {"fireplug.n.01"},
    "stop sign": {"signboard.n.01"},  # the only physical sense of "sign"
    "handbag": {"bag.n.04"},
    "tie": {"necktie.n.01"},
    "suitcase": {"bag.n.06"},
    "skis": {"ski.n.01"},
    "sports ball": {"ball.n.01"},
    "kite": {"kite.n.03"},
    "wine glass": {"glass.n.02"},
    "knife": {"knife.n.01"},
    "broccoli": {"broccoli.n.02"},
    "hot dog": {"hotdog.n.02"},
    "donut": {"doughnut.n.02"},
    "cake": {"cake.n.03"},
    "couch": {"sofa.n.01"},
    "potted plant": {"plant.n.02"},
    "toilet": {"toilet.n.02"},
    "tv": {"television_receiver.n.01"},
    "mouse": {"mouse.n.04"},
    "remote": {"remote_control.n.01"},
    "cell phone": {"telephone.n.01"},
    "microwave": {"microwave.n.02"},
    "toaster": {"toaster.n.02"},
    "teddy bear": {"teddy.n.01"},
    "hair drier": {"hand_blower.n.01"},
}
MAX_WRONG = 6


def expected(label: str) -> set[str]:
    return EXPECTED.get(label, {f"{label.replace(' ', '_')}.n.01"})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from trackref3d.language.lexicon import Lexicon, encoder_similarity
    from trackref3d.perception.registry import load_text_encoder
    from trackref3d.synth.categories import CATEGORIES

    lexicon = Lexicon()
    similarity = encoder_similarity(load_text_encoder("minilm", device="cpu"))
    synthref = list(CATEGORIES)
    rows, wrong = [], {"synthref": 0, "synthref-context": 0, "coco": 0}
    for source, labels in (("synthref", synthref), ("coco", COCO)):
        for label in labels:
            alone = lexicon.sense(label, None, similarity)
            ok = alone is not None and alone.name in expected(label)
            wrong[source] += not ok
            cells = [
                source,
                label,
                alone.name if alone else "-",
                alone.gloss.split(";")[0] if alone else "-",
                ", ".join(alone.hypernyms) if alone else "-",
                "ok" if ok else "WRONG",
            ]
            if source == "synthref":
                ctx = lexicon.sense(label, None, similarity, context=[c for c in synthref if c != label])
                ok_ctx = ctx is not None and ctx.name in expected(label)
                wrong["synthref-context"] += not ok_ctx
                cells.append(f"{ctx.name if ctx else '-'} ({'ok' if ok_ctx else 'WRONG'})")
            else:
                cells.append("")
            rows.append(cells)
    header = ["set", "label", "sense (label alone)", "gloss", "hypernyms given", "", "with the scene's other categories"]
    if args.markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for r in rows:
            print("| " + " | ".join(c.replace("|", "/") for c in r) + " |")
    else:
        for r in rows:
            print("  ".join(r))
    n_syn, n_coco = len(synthref), len(COCO)
    print(
        f"\nwrong picks: SynthRef {wrong['synthref']}/{n_syn} alone, {wrong['synthref-context']}/{n_syn} with context; "
        f"COCO {wrong['coco']}/{n_coco} alone"
    )
    return 1 if wrong["synthref"] + wrong["coco"] > MAX_WRONG else 0


if __name__ == "__main__":
    sys.exit(main())
