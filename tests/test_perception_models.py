"""Florence-2 detection/captioning and SAM-2 segmentation through the public specs, on tiny
random models saved to disk, run on real fox images. No network: loads are local only."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from trackref3d.errors import ConfigError
from trackref3d.perception import load_captioner, load_detector, load_segmenter
from trackref3d.perception.base import ordered_descriptions
from trackref3d.perception.florence2 import CAPTION_TASKS, caption_text, detections_from_parsed, quantize_box
from trackref3d.perception.sam2 import preprocess_image, scale_boxes, upsample_masks
from trackref3d.scene import load_scene

from perception_models import build_florence2, build_sam2
from sample_data import sample

# Seed 1: the random tiny Florence-2 emits "<phrase><loc_a><loc_b><loc_c><loc_d>" on the fox
# images, so the full parse path yields boxes (most seeds generate only unparseable tokens).
FLORENCE_SEED = 1
FOX_H, FOX_W = 480, 270


@pytest.fixture(scope="module")
def florence_dir(tmp_path_factory):
    return build_florence2(tmp_path_factory.getbasetemp() / "models" / "florence2", seed=FLORENCE_SEED)


@pytest.fixture(scope="module")
def sam_dir(tmp_path_factory):
    return build_sam2(tmp_path_factory.getbasetemp() / "models" / "sam2")


@pytest.fixture(scope="module")
def fox():
    scene = load_scene(str(sample("fox")))
    return scene, [scene.load_image(i) for i in range(3)]


@pytest.fixture(scope="module")
def detector(florence_dir):
    return load_detector(f"florence2:{florence_dir}?max_new_tokens=40&batch_size=2")


@pytest.fixture(scope="module")
def segmenter(sam_dir):
    return load_segmenter(f"sam2:{sam_dir}")


def test_post_processing_of_a_known_token_string(detector):
    text = "</s><s>chair<loc_100><loc_200><loc_300><loc_400>red cup<loc_0><loc_0><loc_999><loc_999></s>"
    # Through the tokenizer and back, as the pipeline decodes generated ids.
    ids = detector.florence.processor.tokenizer(text, add_special_tokens=False)["input_ids"]
    decoded = detector.florence.processor.batch_decode([ids], skip_special_tokens=False)[0]
    parsed = detector.florence.parse(decoded, "<OD>", (FOX_H, FOX_W))
    # bins are dequantised to bin centres of the 270x480 image: (100.5 * 0.27, 200.5 * 0.48, ...), truncated
    assert parsed == {"bboxes": [[27, 96, 81, 192], [0, 0, 269, 479]], "labels": ["chair", "red cup"]}
    d = detections_from_parsed(parsed, "0001", (FOX_H, FOX_W))
    assert d.boxes.dtype == np.float32 and d.boxes.tolist() == [[27, 96, 81, 192], [0, 0, 269, 479]]
    assert d.labels == ("chair", "red cup") and d.scores.tolist() == [1.0, 1.0] and d.masks is None
    # Zero-area boxes and empty labels (what broken generations produce) are dropped.
    junk = detections_from_parsed({"bboxes": [[5, 5, 5, 9], [1, 1, 9, 9]], "labels": ["a", " "]}, "v", (FOX_H, FOX_W))
    assert len(junk) == 0


def test_quantize_box_inverts_the_processor(detector):
    pp = detector.florence.processor.post_processor
    box = [27.3, 96.0, 81.9, 470.2]
    bins = quantize_box(box, (FOX_H, FOX_W))
    back = pp.dequantize(torch.tensor([bins]), size=(FOX_W, FOX_H))[0].tolist()
    assert bins == pp.quantize(torch.tensor([box]), size=(FOX_W, FOX_H))[0].tolist()
    assert all(abs(a - b) <= 0.48 + 1 for a, b in zip(back, box))


def test_detect_then_segment_on_fox(detector, segmenter, fox):
    scene, images = fox
    ids = [v.view_id for v in scene.views[:3]]
    dets = detector.detect(images, ids)
    assert [d.view_id for d in dets] == ids
    assert sum(len(d) for d in dets) > 0
    for d in dets:
        assert d.image_size == (FOX_H, FOX_W)
        assert d.boxes.dtype == np.float32 and d.boxes.shape == (len(d), 4) and d.scores.shape == (len(d),)
        assert (d.boxes >= 0).all() and (d.boxes[:, [0, 2]] <= FOX_W).all() and (d.boxes[:, [1, 3]] <= FOX_H).all()
    # Pixels of the original image, not of the 128x128 processor input.
    assert max(float(d.boxes[:, 3].max(initial=0)) for d in dets) > 128
    masks = segmenter.segment_batch(images, [d.boxes for d in dets])
    for d, m in zip(dets, masks):
        assert m.dtype == bool and m.shape == (len(d), FOX_H, FOX_W)
        withm = d.with_masks(m)
        assert np.array_equal(withm.mask_array(), m)
    # Batching does not change the answer.
    assert detector.detect(images[:1], ids[:1])[0] == dets[0]


def test_detector_options_are_checked(florence_dir):
    with pytest.raises(ConfigError, match="needs prompt"):
        load_detector(f"florence2:{florence_dir}?task=OPEN_VOCABULARY_DETECTION")
    with pytest.raises(ConfigError, match="not a detection task"):
        load_detector(f"florence2:{florence_dir}?task=<CAPTION>")
    with pytest.raises(ConfigError, match="unsupported option"):
        load_detector(f"florence2:{florence_dir}?beams=3")
    ovd = load_detector(f"florence2:{florence_dir}?task=<OPEN_VOCABULARY_DETECTION>&prompt=a%20fox&max_new_tokens=8")
    assert ovd.prompt == "<OPEN_VOCABULARY_DETECTION>a fox"


def test_caption_parsing_of_a_known_token_string(detector):
    # A generation as the pipeline decodes it (special tokens kept), through the tokenizer and back.
    fl = detector.florence
    ids = fl.processor.tokenizer("</s><s>a red fox<loc_12><loc_3> on grass</s><pad><pad>", add_special_tokens=False)
    text = fl.processor.batch_decode([ids["input_ids"]], skip_special_tokens=False)[0]
    for task in CAPTION_TASKS:
        assert caption_text(fl.parse(text, task, (FOX_H, FOX_W))) == "a red fox on grass"
    assert caption_text("<pad></s>") == ""


def test_captioner_prompts_generations_and_order(florence_dir, fox):
    _, images = fox
    cap = load_captioner(f"florence2:{florence_dir}?max_new_tokens=12")
    calls = []
    real = cap.florence.model.generate

    def generate(**kwargs):  # records what reaches the real model, then runs it
        ids = real(**kwargs)
        calls.append((kwargs, ids))
        return ids

    cap.florence.model.generate = generate
    mask = np.zeros((FOX_H, FOX_W), bool)
    mask[100:300, 50:200] = True  # box [50, 100, 200, 300] in the 270x480 image
    out = cap.describe(images[0], mask, context="fox")
    # One batched generation: region on the whole image, then caption and detailed caption of the crop.
    assert len(calls) == 1
    kwargs, ids = calls[0]
    prompts = cap.florence.processor.batch_decode(kwargs["input_ids"], skip_special_tokens=True)
    bins = [int(50 / (FOX_W / 1000)), int(100 / (FOX_H / 1000)), int(200 / (FOX_W / 1000)), int(300 / (FOX_H / 1000))]
    assert bins == [185, 208, 740, 625] == quantize_box([50, 100, 200, 300], (FOX_H, FOX_W))
    assert [p.strip() for p in prompts] == [
        "What does the region <loc_185><loc_208><loc_740><loc_625> describe?",
        "What does the image describe?",
        "Describe in detail what is shown in the image.",
    ]
    pv = kwargs["pixel_values"]
    assert pv.shape[0] == 3 and torch.equal(pv[1], pv[2]) and not torch.equal(pv[0], pv[1])
    # Rows 1-2 show the context crop: 2x the 150x200 box around its centre (125, 200), clipped to the image.
    crop = images[0][0:400, 0:270]
    assert torch.allclose(
        pv[1], cap.florence.processor(text=["<CAPTION>"], images=[crop], return_tensors="pt")["pixel_values"][0]
    )
    # The result is the parsed real generations, context first, then short to long.
    texts = cap.florence.processor.batch_decode(ids, skip_special_tokens=False)
    expected = [caption_text(cap.florence.parse(t, task, (FOX_H, FOX_W))) for t, task in zip(texts, CAPTION_TASKS)]
    assert out == ordered_descriptions("fox", expected)
    assert out[0] == "fox" and all(isinstance(t, str) and t for t in out)
    assert [len(t) for t in out[1:]] == sorted(len(t) for t in out[1:])
    assert not any("<loc_" in t or "<pad>" in t for t in out)
    with pytest.raises(ValueError, match="does not match"):
        cap.describe(images[0], mask[:10])


def test_missing_weights_are_named(tmp_path, florence_dir, sam_dir):
    with pytest.raises(ConfigError, match="does not exist"):
        load_detector(f"florence2:{tmp_path / 'nope'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError) as err:
        load_detector(f"florence2:{tmp_path / 'empty'}")
    msg = str(err.value)
    assert "no config.json" in msg and "model.safetensors or" in msg and "pytorch_model.bin" in msg
    assert "tokenizer" in msg and "processor_config.json" in msg
    partial = tmp_path / "partial"
    shutil.copytree(sam_dir, partial)
    (partial / "model.safetensors").unlink()
    with pytest.raises(ConfigError, match=r"no model\.safetensors or .*\(weights\)") as err:
        load_segmenter(f"sam2:{partial}")
    assert "no config.json" not in str(err.value)
    with pytest.raises(ConfigError, match="expected 'sam2'"):
        load_segmenter(f"sam2:{florence_dir}")
    with pytest.raises(ConfigError, match="needs a local model directory"):
        load_segmenter("sam2")


def test_hugging_face_cache_folder(tmp_path, sam_dir):
    entry = tmp_path / "hub" / "models--facebook--sam2.1-hiera-tiny"
    shutil.copytree(sam_dir, entry / "snapshots" / "abc123")
    (entry / "snapshots" / "old").mkdir()
    (entry / "refs").mkdir()
    (entry / "refs" / "main").write_text("abc123\n")
    seg = load_segmenter(f"sam2:{entry}")
    assert seg.model_dir == entry / "snapshots" / "abc123"
    (entry / "refs" / "main").unlink()
    with pytest.raises(ConfigError, match="several snapshots"):
        load_segmenter(f"sam2:{entry}")


# --------------------------------------------------------------------------- SAM-2 pre/post-processing


def test_a_box_maps_to_the_right_place_after_resize():
    img = np.zeros((FOX_H, FOX_W, 3), np.uint8)
    box = np.array([[40, 120, 200, 360]], np.float32)  # x1, y1, x2, y2 in the 270x480 image
    img[120:360, 40:200] = 255
    x = preprocess_image(img, 256)
    assert x.shape == (3, 256, 256) and x.dtype == torch.float32
    bright = (x[0] > 0.5).numpy()  # white normalises to (1 - 0.485) / 0.229 > 2, black to < -2
    rows, cols = np.flatnonzero(bright.any(1)), np.flatnonzero(bright.any(0))
    scaled = scale_boxes(box, (FOX_H, FOX_W), 256)[0]
    assert np.allclose(scaled, [40 * 256 / 270, 120 * 256 / 480, 200 * 256 / 270, 360 * 256 / 480])
    # The drawn rectangle lands where the scaled box says (within a pixel of resampling blur).
    assert abs(cols[0] - scaled[0]) <= 1 and abs(cols[-1] + 1 - scaled[2]) <= 1
    assert abs(rows[0] - scaled[1]) <= 1 and abs(rows[-1] + 1 - scaled[3]) <= 1


def test_normalisation_is_imagenet():
    img = np.full((10, 20, 3), 128, np.uint8)
    x = preprocess_image(img, 32)
    expected = (128 / 255 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    assert np.allclose(x.mean(dim=(1, 2)).numpy(), expected, atol=1e-5)


def test_mask_upsampling_preserves_a_disc():
    n = 64
    yy, xx = np.mgrid[0:n, 0:n] + 0.5
    low = np.where((xx - 24) ** 2 + (yy - 40) ** 2 < 12**2, 8.0, -8.0)[None]
    up = upsample_masks(torch.tensor(low), (FOX_H, FOX_W)).numpy()[0]
    assert up.shape == (FOX_H, FOX_W) and up.dtype == bool
    # The same disc in original pixels: an ellipse scaled by (W / 64, H / 64).
    Y, X = np.mgrid[0:FOX_H, 0:FOX_W] + 0.5
    ell = ((X * n / FOX_W - 24) ** 2 + (Y * n / FOX_H - 40) ** 2) < 12**2
    iou = (up & ell).sum() / (up | ell).sum()
    assert iou > 0.97
    assert upsample_masks(torch.zeros((0, 8, 8)), (5, 6)).shape == (0, 5, 6)


def test_segmenter_outputs_and_best_iou(segmenter, sam_dir, fox):
    _, images = fox
    boxes = np.array([[10, 20, 100, 200], [50, 50, 260, 470]], np.float32)
    masks, iou = segmenter.predict(images[0], boxes)
    assert masks.shape == (2, FOX_H, FOX_W) and masks.dtype == bool and iou.shape == (2,) and iou.dtype == np.float32
    assert segmenter.segment(images[0], np.zeros((0, 4))).shape == (0, FOX_H, FOX_W)
    # multimask_output=True keeps the mask with the best predicted IoU: check against the raw model.
    multi = load_segmenter(f"sam2:{sam_dir}?multimask_output=true")
    m2, iou2 = multi.predict(images[0], boxes)
    pv = preprocess_image(images[0], multi.input_size)[None]
    with torch.no_grad():
        raw = multi.model(
            pixel_values=pv,
            input_boxes=torch.from_numpy(scale_boxes(boxes, (FOX_H, FOX_W), multi.input_size))[None],
            multimask_output=True,
        )
    best = raw.iou_scores[0].argmax(1)
    assert raw.pred_masks.shape[2] == 3
    assert np.allclose(iou2, raw.iou_scores[0, [0, 1], best].numpy(), atol=1e-5)
    ref = upsample_masks(raw.pred_masks[0, [0, 1], best], (FOX_H, FOX_W)).numpy()
    assert (ref == m2).mean() > 0.999
    with pytest.raises(ValueError, match="x2 >= x1"):
        segmenter.segment(images[0], np.array([[5, 5, 1, 1]]))
