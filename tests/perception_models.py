"""Tiny, randomly initialised Florence-2, SAM-2, Idefics3 (SmolVLM) and BERT models built in-process (no download),
saved like real checkpoints so tests load them through the public specs.

Configs follow ../shared/docs/ENV-NOTES.md ("Models"). Each builder is cached per session
directory, so several test modules share one build.
"""

from __future__ import annotations

from pathlib import Path

FLORENCE_TASK_TOKENS = [
    "<od>",
    "</od>",
    "<ocr>",
    "</ocr>",
    "<poly>",
    "</poly>",
    "<sep>",
    "<cap>",
    "</cap>",
    "<dcap>",
    "</dcap>",
    "<ncap>",
    "</ncap>",
    "<grounding>",
    "</grounding>",
    "<seg>",
    "</seg>",
    "<region_cap>",
    "</region_cap>",
    "<region_to_desciption>",
    "</region_to_desciption>",
    "<proposal>",
    "</proposal>",
    "<and>",
]
POST_PROCESSOR_TASKS = [
    "ocr",
    "phrase_grounding",
    "pure_text",
    "description_with_bboxes",
    "description_with_polygons",
    "polygons",
    "bboxes",
    "description_with_bboxes_or_polygons",
]
_built: dict[str, Path] = {}


def florence2_tokenizer():
    """A byte-level BPE BART tokenizer (no merges: one token per byte) with Florence-2's
    ``<loc_0>``..``<loc_999>``, task tokens and the ``<image>`` token."""
    from tokenizers import pre_tokenizers
    from transformers import BartTokenizer

    vocab = {"<pad>": 0, "<unk>": 1, "<s>": 2, "</s>": 3, "<mask>": 4}
    for ch in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[ch] = len(vocab)
    tok = BartTokenizer(vocab=vocab, merges=[], extra_special_tokens={"image_token": "<image>"})
    tok.add_tokens([f"<loc_{i}>" for i in range(1000)] + FLORENCE_TASK_TOKENS)
    return tok


def build_florence2(directory: Path, seed: int = 0) -> Path:
    import torch
    from transformers import (
        BartConfig,
        CLIPImageProcessor,
        Florence2Config,
        Florence2ForConditionalGeneration,
        Florence2Processor,
    )
    from transformers.models.florence2.configuration_florence2 import Florence2VisionConfig

    key = f"florence2:{directory}"
    if key in _built:
        return _built[key]
    tok = florence2_tokenizer()
    image_processor = CLIPImageProcessor(
        size={"height": 128, "width": 128},
        crop_size={"height": 128, "width": 128},
        do_center_crop=False,
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
        resample=3,
    )
    # Florence2Processor reads this off its image processor; CLIPImageProcessor does not declare it.
    image_processor.image_seq_length = (128 // 32) ** 2 + 1
    processor = Florence2Processor(
        image_processor=image_processor, tokenizer=tok, post_processor_config={t: {} for t in POST_PROCESSOR_TASKS}
    )
    vision = Florence2VisionConfig(
        depths=[1, 1, 1, 1],
        embed_dim=[16, 32, 32, 64],
        num_heads=[1, 2, 2, 4],
        num_groups=[1, 2, 2, 4],
        window_size=4,
        projection_dim=32,
    )
    text = BartConfig(
        vocab_size=len(tok),
        d_model=32,
        encoder_layers=1,
        decoder_layers=1,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        max_position_embeddings=1100,
        pad_token_id=0,
        bos_token_id=2,
        eos_token_id=3,
        decoder_start_token_id=2,
        # Configs take generation and legacy keys through a kwargs wrapper their signature does not show.
        forced_bos_token_id=2,
        forced_eos_token_id=3,
    )
    torch.manual_seed(seed)
    model = Florence2ForConditionalGeneration(
        Florence2Config(vision_config=vision, text_config=text, image_token_id=tok.image_token_id)
    )
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    _built[key] = directory
    return directory


def build_sam2(directory: Path, seed: int = 0, image_size: int = 256) -> Path:
    import torch
    from transformers import Sam2Config, Sam2Model
    from transformers.models.sam2.configuration_sam2 import (
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
    )

    key = f"sam2:{directory}"
    if key in _built:
        return _built[key]
    s = image_size
    backbone = Sam2HieraDetConfig(
        hidden_size=16,
        num_attention_heads=1,
        image_size=[s, s],
        blocks_per_stage=[1, 1, 2, 1],
        embed_dim_per_stage=[16, 32, 64, 128],
        num_attention_heads_per_stage=[1, 1, 2, 2],
        window_size_per_stage=[4, 4, 4, 4],
        global_attention_blocks=[3],
        window_positional_embedding_background_size=[4, 4],
    )
    vision = Sam2VisionConfig(
        backbone_config=backbone,
        backbone_channel_list=[128, 64, 32, 16],
        backbone_feature_sizes=[[s // 4, s // 4], [s // 8, s // 8], [s // 16, s // 16]],
        fpn_hidden_size=32,
    )
    prompt = Sam2PromptEncoderConfig(hidden_size=32, image_size=s, patch_size=16, mask_input_channels=4)
    decoder = Sam2MaskDecoderConfig(
        hidden_size=32, mlp_dim=64, num_hidden_layers=1, num_attention_heads=2, iou_head_hidden_dim=32
    )
    torch.manual_seed(seed)
    model = Sam2Model(Sam2Config(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder))
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(directory)
    _built[key] = directory
    return directory


def build_bert(directory: Path, seed: int = 0) -> Path:
    """A tiny random BertModel with MiniLM's tokenizer files (a BERT-style folder)."""
    import shutil

    import torch
    from transformers import BertConfig, BertModel

    from trackref3d.perception.text import packaged_minilm_dir

    key = f"bert:{directory}"
    if key in _built:
        return _built[key]
    src = packaged_minilm_dir()
    directory.mkdir(parents=True, exist_ok=True)
    for name in ("tokenizer.json", "tokenizer_config.json", "vocab.txt", "special_tokens_map.json"):
        shutil.copyfile(src / name, directory / name)
    torch.manual_seed(seed)
    cfg = BertConfig(vocab_size=30522, hidden_size=24, num_hidden_layers=1, num_attention_heads=2, intermediate_size=48)
    BertModel(cfg).save_pretrained(directory)
    _built[key] = directory
    return directory


# SmolVLM-Instruct's chat template (HuggingFaceTB/SmolVLM-Instruct, an Idefics3 model).
SMOLVLM_CHAT_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}"
    "{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}"
    "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}"
    "{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}"
    "{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}"
)
IDEFICS3_SPECIAL_TOKENS = ["<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>", "<image>", "<global-img>"] + [
    f"<row_{i}_col_{j}>" for i in range(1, 7) for j in range(1, 7)
]


def idefics3_tokenizer():
    """A byte-level BPE tokenizer (no merges: one token per byte) with Idefics3's image tokens.
    Like Llama tokenizers it prepends its BOS (``<|im_start|>``) when adding special tokens,
    which is also where the chat template starts: a caller must not add it twice."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<|endoftext|>": 0, "<unk>": 1}
    for ch in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[ch] = len(vocab)
    for t in IDEFICS3_SPECIAL_TOKENS:
        vocab[t] = len(vocab)
    tk = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    tk.post_processor = processors.TemplateProcessing(
        single="<|im_start|> $A", pair="<|im_start|> $A $B", special_tokens=[("<|im_start|>", vocab["<|im_start|>"])]
    )
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk,
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|endoftext|>",
        unk_token="<unk>",
    )
    tok.add_special_tokens({"additional_special_tokens": IDEFICS3_SPECIAL_TOKENS})
    return tok


def build_idefics3(directory: Path, seed: int = 0) -> Path:
    """A tiny Idefics3 (the architecture of SmolVLM-Instruct): SigLIP-style vision tower on 32 px
    tiles with 16 px patches, pixel-shuffle connector (scale 2, so one ``<image>`` token per
    tile), a 1-layer Llama; the PIL image processor (images up to 64 px, split into 32 px
    tiles plus a global tile), no torchvision."""
    import torch
    from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3Processor
    from transformers.models.idefics3.image_processing_pil_idefics3 import Idefics3ImageProcessorPil

    key = f"idefics3:{directory}"
    if key in _built:
        return _built[key]
    tok = idefics3_tokenizer()
    image_processor = Idefics3ImageProcessorPil(size={"longest_edge": 64}, max_image_size={"longest_edge": 32})
    processor = Idefics3Processor(
        image_processor=image_processor, tokenizer=tok, image_seq_len=1, chat_template=SMOLVLM_CHAT_TEMPLATE
    )
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=16)
    text = dict(
        model_type="llama",
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=512,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    config = Idefics3Config(
        vision_config=vision,
        text_config=text,
        scale_factor=2,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        # A legacy key the config's kwargs wrapper accepts; its signature does not show it.
        pad_token_id=tok.pad_token_id,
    )
    torch.manual_seed(seed)
    model = Idefics3ForConditionalGeneration(config)
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    _built[key] = directory
    return directory
