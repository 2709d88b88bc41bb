"""The ``vlm`` captioner end to end on a tiny random Idefics3 (SmolVLM-Instruct's
architecture) saved to disk and loaded through the public spec, on a real fox image."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from trackref3d.errors import ConfigError
from trackref3d.perception import load_captioner
from trackref3d.perception.base import ordered_descriptions
from trackref3d.perception.vlm import split_descriptions
from trackref3d.scene import load_scene

from perception_models import build_idefics3
from sample_data import sample

PROMPT = "Describe the {label} briefly."


@pytest.fixture(scope="module")
def vlm_dir(tmp_path_factory):
    return build_idefics3(tmp_path_factory.getbasetemp() / "models" / "idefics3")


@pytest.fixture(scope="module")
def fox_image():
    return load_scene(str(sample("fox"))).load_image(0)


@pytest.fixture(scope="module")
def fox_mask(fox_image):
    mask = np.zeros(fox_image.shape[:2], bool)
    mask[100:300, 50:200] = True
    return mask


def record_generate(model):
    """Wrap ``model.generate`` to record its inputs and outputs; it still runs the real one."""
    calls = []
    real = model.generate

    def generate(**kwargs):
        ids = real(**kwargs)
        calls.append((kwargs, ids))
        return ids

    model.generate = generate
    return calls


def test_split_and_order_descriptions():
    assert split_descriptions("1. a fox\n- an orange fox on grass\n\n* a fox\nb) tiny") == [
        "tiny",
        "a fox",
        "an orange fox on grass",
    ]
    # The context comes first even when a description is shorter; it is not repeated.
    assert ordered_descriptions("red fox", ["a fox sitting on grass", "fox", "red fox", " ", "fox"]) == [
        "red fox",
        "fox",
        "a fox sitting on grass",
    ]
    assert ordered_descriptions(None, ["bb", "a", ""]) == ["a", "bb"]


def test_vlm_describe_end_to_end(vlm_dir, fox_image, fox_mask):
    cap = load_captioner(f"vlm:{vlm_dir}?max_new_tokens=8&prompt=Describe%20the%20%7Blabel%7D%20briefly.&device=cpu")
    assert cap.prompt == PROMPT
    tok = cap.processor.tokenizer
    calls = record_generate(cap.model)
    out = cap.describe(fox_image, fox_mask, context="fox")
    assert len(calls) == 1
    kwargs, ids = calls[0]
    input_ids = kwargs["input_ids"]
    # What reached the model: the chat template around the crop's image tokens and the prompt
    # with {label} replaced, with exactly one BOS.
    prompt_text = tok.decode(input_ids[0])
    assert prompt_text.startswith("<|im_start|>User:<fake_token_around_image>") and prompt_text.count("<|im_start|>") == 1
    assert prompt_text.endswith(
        "<global-img><image><fake_token_around_image>Describe the fox briefly.<end_of_utterance>\nAssistant:"
    )
    label_ids = tok(" fox briefly", add_special_tokens=False)["input_ids"]
    row = input_ids[0].tolist()
    assert any(row[i : i + len(label_ids)] == label_ids for i in range(len(row)))
    # Image tokens expanded: one per tile (the crop split into 32 px tiles plus a global tile).
    pixel_values = kwargs["pixel_values"]
    tiles = pixel_values.shape[1]
    assert tiles > 1 and row.count(tok.convert_tokens_to_ids("<image>")) == tiles * cap.processor.image_seq_len
    assert pixel_values.dtype == cap.model.dtype == torch.float32
    # The output is the real generation after the prompt, parsed: context first, then short to long.
    answer = tok.decode(ids[0, input_ids.shape[1] :], skip_special_tokens=True)
    assert ids.shape[1] > input_ids.shape[1] and answer.strip()
    assert out == ordered_descriptions("fox", split_descriptions(answer))
    assert isinstance(out, list) and all(isinstance(t, str) and t for t in out)
    assert out[0] == "fox" and len(out) >= 2
    assert [len(t) for t in out[1:]] == sorted(len(t) for t in out[1:])
    # Without context the label is "object" and nothing is prepended.
    bare = cap.describe(fox_image, fox_mask)
    assert "Describe the object briefly." in tok.decode(calls[1][0]["input_ids"][0])
    assert "fox" not in bare and bare == split_descriptions(
        tok.decode(calls[1][1][0, calls[1][0]["input_ids"].shape[1] :], skip_special_tokens=True)
    )
    with pytest.raises(ValueError, match="does not match"):
        cap.describe(fox_image, fox_mask[:10])


def test_vlm_casts_pixel_values_to_the_model_dtype(vlm_dir, fox_image, fox_mask):
    cap = load_captioner(f"vlm:{vlm_dir}?max_new_tokens=2&device=cpu&dtype=bfloat16")
    calls = record_generate(cap.model)
    out = cap.describe(fox_image, fox_mask, context="fox")
    assert cap.model.dtype == torch.bfloat16 and calls[0][0]["pixel_values"].dtype == torch.bfloat16
    assert calls[0][0]["input_ids"].dtype == torch.int64 and out[0] == "fox"


def test_vlm_errors_name_the_folder_and_the_problem(tmp_path, vlm_dir):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"vlm:.*no config\.json.*processor_config\.json"):
        load_captioner(f"vlm:{tmp_path / 'empty'}")
    with pytest.raises(ConfigError, match="prompt must not be empty"):
        load_captioner(f"vlm:{vlm_dir}?prompt=%20")
    with pytest.raises(ConfigError, match="unsupported option"):
        load_captioner(f"vlm:{vlm_dir}?temperature=0.5")
    plain = tmp_path / "no-template"
    shutil.copytree(vlm_dir, plain)
    (plain / "chat_template.jinja").unlink()
    with pytest.raises(ConfigError, match=f"{plain}.*no chat template"):
        load_captioner(f"vlm:{plain}")
