"""Tiny random-weight vision-language models of the three families VLAPlanner supports, written the way a
downloaded checkpoint is laid out: the model (``save_pretrained``), a word-level tokenizer with a chat template,
and the family's image processor. Hidden size 32, 2 text layers, a 1-layer vision tower; nothing downloads."""

from pathlib import Path

import transformers as T
from tokenizers import Tokenizer, models, pre_tokenizers

from roxdrive.vla import COMMAND_WORDS, DEFAULT_PROMPT

FAMILIES = ("qwen2_5_vl", "qwen3_vl", "gemma3")
QWEN_SPECIALS = ["<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>"]
GEMMA_SPECIALS = ["<bos>", "<eos>", "<start_of_turn>", "<end_of_turn>", "<start_of_image>", "<end_of_image>",
                  "<image_soft_token>"]
QWEN_CHAT = ("{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
             "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}"
             "{% endif %}{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n"
             "{% endif %}")
GEMMA_CHAT = ("{{ bos_token }}{% for m in messages %}<start_of_turn>{{ 'model' if m['role'] == 'assistant' else "
              "'user' }}\n{% for c in m['content'] %}{% if c['type'] == 'image' %}<start_of_image>{% else %}"
              "{{ c['text'] }}{% endif %}{% endfor %}<end_of_turn>\n{% endfor %}"
              "{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}")
HIDDEN = 32


def _tokenizer(specials: list[str], chat_template: str, bos: str | None = None) -> T.PreTrainedTokenizerFast:
    """A word-level tokenizer over the default prompt's words, digits and punctuation, plus ``specials``."""
    words = DEFAULT_PROMPT.format(command=" ".join(COMMAND_WORDS), speed=0.0, acceleration=0.0).split()
    pieces = {p for w in words for p in pre_tokenizers.Whitespace().pre_tokenize_str(w)[0:]}
    vocab = {"<pad>": 0, "<unk>": 1}
    for token in [*specials, *sorted(p for p, _ in pieces), *"0123456789.-:/^", "user", "assistant", "model",
                  "system"]:
        vocab.setdefault(token, len(vocab))
    model = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    model.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(),
                                                   pre_tokenizers.Digits(individual_digits=True)])
    tokenizer = T.PreTrainedTokenizerFast(tokenizer_object=model, pad_token="<pad>", unk_token="<unk>",
                                          bos_token=bos, additional_special_tokens=specials)
    tokenizer.chat_template = chat_template
    return tokenizer


def build(family: str, out: Path) -> Path:
    """Write a tiny ``family`` model with its tokenizer and image processor into ``out``; returns ``out``."""
    if family in ("qwen2_5_vl", "qwen3_vl"):
        tokenizer = _tokenizer(QWEN_SPECIALS, QWEN_CHAT)
        ids = {name: tokenizer.convert_tokens_to_ids(token) for name, token in (
            ("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
            ("vision_start_token_id", "<|vision_start|>"), ("vision_end_token_id", "<|vision_end|>"))}
        text = dict(vocab_size=len(tokenizer), hidden_size=HIDDEN, intermediate_size=64, num_hidden_layers=2,
                    num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024,
                    bos_token_id=None, eos_token_id=None, pad_token_id=0)
        vision = dict(depth=1, hidden_size=HIDDEN, intermediate_size=64, num_heads=2, out_hidden_size=HIDDEN)
        if family == "qwen2_5_vl":
            text["rope_parameters"] = {"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 1, 1]}
            vision |= dict(fullatt_block_indexes=[0], window_size=56)
            config = T.Qwen2_5_VLConfig(text_config=text, vision_config=vision, **ids)
            model = T.Qwen2_5_VLForConditionalGeneration(config)
            image_processor = T.Qwen2VLImageProcessorPil(patch_size=14)
        else:
            text |= dict(head_dim=8, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                                      "mrope_section": [2, 1, 1], "mrope_interleaved": True})
            vision |= dict(deepstack_visual_indexes=[0], num_position_embeddings=64, patch_size=16)
            config = T.Qwen3VLConfig(text_config=text, vision_config=vision, **ids)
            model = T.Qwen3VLForConditionalGeneration(config)
            image_processor = T.Qwen2VLImageProcessorPil(patch_size=16)
    elif family == "gemma3":
        tokenizer = _tokenizer(GEMMA_SPECIALS, GEMMA_CHAT, bos="<bos>")
        ids = {name: tokenizer.convert_tokens_to_ids(token) for name, token in (
            ("boi_token_index", "<start_of_image>"), ("eoi_token_index", "<end_of_image>"),
            ("image_token_index", "<image_soft_token>"))}
        text = dict(vocab_size=len(tokenizer), hidden_size=HIDDEN, intermediate_size=64, num_hidden_layers=2,
                    num_attention_heads=2, num_key_value_heads=1, head_dim=16, sliding_window=64,
                    max_position_embeddings=1024, bos_token_id=tokenizer.bos_token_id, eos_token_id=None,
                    pad_token_id=0)
        vision = dict(hidden_size=HIDDEN, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                      image_size=32, patch_size=8)
        config = T.Gemma3Config(text_config=text, vision_config=vision, mm_tokens_per_image=4, **ids)
        model = T.Gemma3ForConditionalGeneration(config)
        # random init leaves the image projection at zero (a checkpoint holds trained values): every image would
        # embed to zeros
        model.model.multi_modal_projector.mm_input_projection_weight.data.normal_(0.0, 0.2)
        image_processor = T.Gemma3ImageProcessorPil(size={"height": 32, "width": 32})
    else:
        raise ValueError(f"unknown family {family!r}; choose one of {FAMILIES}")
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    image_processor.save_pretrained(out)
    return out
