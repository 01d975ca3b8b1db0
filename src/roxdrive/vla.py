"""VLA planners: a Hugging Face vision-language model with the paper's anchor-selection and offset heads
(App. F: "we add and fine-tune an anchor-selection head that predicts a probability distribution over 3,394
trajectory anchors ... and an offset regression head"; Table 4, the in-house VLAs: Gemma-3-4B, Qwen2.5-VL-3B,
Qwen3-VL-2B).

Per decision step and observation: the history frames of the chosen cameras and a text prompt built from the
ego status (driving command, speed, acceleration) go through the model's chat template, its tokenizer and its
image processor; the backbone's last hidden states are pooled (the last prompt token, or the mean over the
prompt) into the scene feature of ``AnchorHeadPlanner``'s two heads. All observations of a call are one padded
batch: the rollout's live sessions of a step are one forward pass.

Needs the ``vla`` extra (``pip install -e ".[vla]"``: transformers, peft); the rest of ``roxdrive`` does not.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from roxdrive.planner import NUM_COMMANDS, AnchorHeadPlanner, PlannerOutput

#: the command words the prompt uses for ``obs.command`` 0, 1, 2.
COMMAND_WORDS = ("turn left", "go straight", "turn right")
#: the default prompt; ``{command}``, ``{speed}`` (m/s) and ``{acceleration}`` (m/s^2) are filled per observation.
DEFAULT_PROMPT = ("You are driving. Command: {command}. Speed: {speed:.1f} m/s. Acceleration: {acceleration:.1f} "
                  "m/s^2. Choose the trajectory.")
DEFAULT_LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")


@dataclass(frozen=True)
class ImageTokens:
    """How a model family marks an image in its prompt.

    The chat template writes ``placeholder`` once per image; the processor of the family replaces it by
    ``prefix + image_token * count + suffix`` (count from the image processor's output for Qwen, fixed for
    Gemma-3), and ``image_token`` positions are flagged 1 in the ``type_ids_key`` input of the model.
    """

    placeholder: str
    image_token: str
    prefix: str
    suffix: str
    type_ids_key: str


def format_prompt(template: str, command: int, speed: float, acceleration: float) -> str:
    """The prompt of one observation: ``template`` with ``{command}`` (``COMMAND_WORDS``), ``{speed}`` and
    ``{acceleration}`` filled in."""
    if not 0 <= command < NUM_COMMANDS:
        raise ValueError(f"command={command}: must be 0 (left), 1 (straight) or 2 (right)")
    return template.format(command=COMMAND_WORDS[command], speed=speed, acceleration=acceleration)


def expand_images(text: str, tokens: ImageTokens, counts: list[int]) -> str:
    """``text`` with its i-th image placeholder replaced by ``prefix + image_token * counts[i] + suffix`` (what
    the family's processor does); the number of placeholders must equal ``len(counts)``."""
    parts = text.split(tokens.placeholder)
    if len(parts) - 1 != len(counts):
        raise ValueError(f"the chat template wrote {len(parts) - 1} image placeholders {tokens.placeholder!r} for "
                         f"{len(counts)} images; the template must emit one per image content item")
    out = [parts[0]]
    for count, rest in zip(counts, parts[1:], strict=True):
        out += [tokens.prefix, tokens.image_token * count, tokens.suffix, rest]
    return "".join(out)


def pool_hidden(hidden: Tensor, attention_mask: Tensor, pooling: Literal["last", "mean"]) -> Tensor:
    """``[B, D]`` features of ``hidden [B, L, D]``: the state at the last attended position (``last``; either
    padding side) or the mean over the attended positions (``mean``) of ``attention_mask [B, L]``."""
    mask = attention_mask.to(hidden.dtype)
    if pooling == "last":
        position = torch.arange(mask.shape[1], device=mask.device) * attention_mask.bool()
        return hidden[torch.arange(len(hidden), device=hidden.device), position.argmax(-1)]
    if pooling == "mean":
        return (hidden * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1.0)
    raise ValueError(f"pooling={pooling!r}: choose 'last' or 'mean'")


def _transformers():
    try:
        import transformers
    except ImportError as err:
        raise ImportError("VLAPlanner needs transformers and peft: pip install -e '.[vla]'") from err
    return transformers


class VLAPlanner(AnchorHeadPlanner):
    """A vision-language model (Qwen2.5-VL, Qwen3-VL or Gemma-3) as the scene encoder of the two heads.

    Args:
        model_name_or_path: a local directory holding the model, its tokenizer (with a chat template) and its
            image processor, e.g. ``hf download Qwen/Qwen3-VL-2B-Instruct --local-dir models/Qwen3-VL-2B-Instruct``, or a
            hub id (downloaded on first use).
        num_anchors: K (the in-house vocabulary: 3,394 anchors of RAD); horizon: n points (36 = 3 s at 12 Hz).
        history_frames: T_h frames per observation (the data's ``history_frames``); cameras: C per frame.
        camera_indices: which cameras' frames enter the prompt (None: all C, e.g. ``[0]`` the front camera);
            the images are ordered oldest first, cameras in order within a frame.
        prompt_template: the user text after the images (``format_prompt``: ``{command}``, ``{speed}``,
            ``{acceleration}``).
        system_prompt: an optional system turn of the chat.
        pooling: ``last`` (the last prompt token, after the chat template's generation prompt) or ``mean``.
        fine_tuning: ``full`` (every weight trains; the paper fine-tunes its VLAs), ``frozen`` (only the heads
            and the anchor embedding; the backbone runs without gradients) or ``lora`` (peft adapters).
        lora_rank, lora_alpha, lora_dropout, lora_target_modules: the LoRA adapters (rank 16, alpha 32,
            dropout 0: a dropout would make the update's log-probabilities differ from the rollout's; the
            attention projections of every layer that has them, vision tower included).
        gradient_checkpointing: recompute the backbone's activations in the backward pass (GPU memory).
        bf16_autocast: run the backbone under bf16 autocast; the heads stay float32.
        dtype: the backbone's weight dtype (``float32``; ``bfloat16`` halves its memory, for frozen or LoRA).
        temperature: initial tau (m) of the heads' nearest-anchor prior.

    The backbone is the model without its language-model head (``AutoModel``); its trainable parameters are
    ``backbone_parameters()`` (0.1x the head learning rate in RL, as the paper), with the anchor embedding.
    """

    def __init__(self, model_name_or_path: str, num_anchors: int = 3394, horizon: int = 36,
                 history_frames: int = 3, cameras: int = 1, camera_indices: list[int] | None = None,
                 prompt_template: str = DEFAULT_PROMPT, system_prompt: str | None = None,
                 pooling: Literal["last", "mean"] = "last",
                 fine_tuning: Literal["full", "frozen", "lora"] = "full", lora_rank: int = 16,
                 lora_alpha: float = 32.0, lora_dropout: float = 0.0, lora_target_modules: list[str] | None = None,
                 gradient_checkpointing: bool = False, bf16_autocast: bool = False,
                 dtype: Literal["float32", "bfloat16"] = "float32", temperature: float = 1.0):
        super().__init__(num_anchors, horizon)
        self.save_init_args(locals())
        camera_indices = list(range(cameras)) if camera_indices is None else list(camera_indices)
        problems = []
        if history_frames < 1 or cameras < 1:
            problems.append(f"history_frames={history_frames} and cameras={cameras} must be >= 1")
        if not camera_indices or any(not 0 <= c < cameras for c in camera_indices):
            problems.append(f"camera_indices={camera_indices}: need indices in [0, {cameras})")
        if pooling not in ("last", "mean"):
            problems.append(f"pooling={pooling!r}: choose 'last' or 'mean'")
        if fine_tuning not in ("full", "frozen", "lora"):
            problems.append(f"fine_tuning={fine_tuning!r}: choose 'full', 'frozen' or 'lora'")
        if fine_tuning == "lora" and (lora_rank < 1 or not lora_alpha > 0 or not 0 <= lora_dropout < 1):
            problems.append(f"LoRA needs lora_rank={lora_rank} >= 1, lora_alpha={lora_alpha} > 0 and "
                            f"lora_dropout={lora_dropout} in [0, 1)")
        if dtype not in ("float32", "bfloat16"):
            problems.append(f"dtype={dtype!r}: choose 'float32' or 'bfloat16'")
        try:
            format_prompt(prompt_template, 1, 0.0, 0.0)
        except (KeyError, IndexError, ValueError) as err:
            problems.append(f"prompt_template {prompt_template!r} does not format with command, speed and "
                            f"acceleration ({type(err).__name__}: {err})")
        if problems:
            raise ValueError("VLAPlanner: " + "; ".join(problems))
        self.history_frames, self.cameras, self.camera_indices = history_frames, cameras, camera_indices
        self.prompt_template, self.system_prompt, self.pooling = prompt_template, system_prompt, pooling
        self.fine_tuning, self.bf16_autocast = fine_tuning, bf16_autocast

        transformers = _transformers()
        where = f"VLAPlanner({model_name_or_path!r})"
        try:
            config = transformers.AutoConfig.from_pretrained(model_name_or_path)
            self.tokenizer = transformers.AutoTokenizer.from_pretrained(model_name_or_path)
            self.image_processor = transformers.AutoImageProcessor.from_pretrained(model_name_or_path)
        except (OSError, ValueError) as err:
            raise ValueError(f"{where}: cannot load the model's config, tokenizer or image processor "
                             f"({'a directory' if os.path.isdir(model_name_or_path) else 'not a local directory'}): "
                             f"{err}") from err
        self.image_tokens = self._image_tokens(config, self.tokenizer, where)
        if not self.tokenizer.chat_template:
            raise ValueError(f"{where}: the tokenizer has no chat template (chat_template.jinja or "
                             "tokenizer_config.json's chat_template); the prompt goes through the model's own template")
        model = transformers.AutoModel.from_pretrained(model_name_or_path, dtype=getattr(torch, dtype))
        if gradient_checkpointing:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if fine_tuning == "lora":
            import peft

            lora = peft.LoraConfig(r=lora_rank, lora_alpha=lora_alpha, lora_dropout=lora_dropout,
                                   target_modules=list(lora_target_modules or DEFAULT_LORA_TARGETS))
            model = peft.get_peft_model(model, lora)
        elif fine_tuning == "frozen":
            model.requires_grad_(False)
        self.backbone = model
        self.build_heads(config.get_text_config().hidden_size, temperature)

    @staticmethod
    def _image_tokens(config: Any, tokenizer: Any, where: str) -> ImageTokens:
        """The image marking of the model's family, its tokens named by the ids in the model's config."""
        family = config.model_type
        if family in ("qwen2_5_vl", "qwen3_vl"):
            image = tokenizer.convert_ids_to_tokens(config.image_token_id)
            return ImageTokens(image, image, "", "", "mm_token_type_ids")
        if family == "gemma3":
            boi, eoi, image = tokenizer.convert_ids_to_tokens([config.boi_token_index, config.eoi_token_index,
                                                              config.image_token_index])
            return ImageTokens(boi, image, f"\n\n{boi}", f"{eoi}\n\n", "token_type_ids")
        raise ValueError(f"{where}: model_type {family!r} is not supported; VLAPlanner supports qwen2_5_vl, "
                         "qwen3_vl and gemma3")

    def _image_token_counts(self, processed: dict[str, Tensor], images: int) -> list[int]:
        """Tokens per image: Qwen's merged patch grid ``t * h * w / merge^2``, Gemma-3's fixed count."""
        if "image_grid_thw" in processed:
            merge = self.image_processor.merge_size
            return (processed["image_grid_thw"].prod(-1) // merge**2).tolist()
        return [self.backbone.config.mm_tokens_per_image] * images

    def messages(self, text: str) -> list[dict[str, Any]]:
        """The chat of one observation: optional system turn, then the images and the prompt as the user turn."""
        images = [{"type": "image"} for _ in range(self.history_frames * len(self.camera_indices))]
        user = {"role": "user", "content": [*images, {"type": "text", "text": text}]}
        system = [{"role": "system", "content": [{"type": "text", "text": self.system_prompt}]}]
        return [*(system if self.system_prompt else []), user]

    def encode_inputs(self, obs: Any) -> dict[str, Tensor]:
        """The backbone's inputs for a batch of observations (one padded batch, on the planner's device)."""
        frames = obs.frames
        if frames.dim() != 6 or frames.shape[1] != self.history_frames or frames.shape[2] != self.cameras:
            raise ValueError(f"obs.frames must have shape [B, T_h={self.history_frames}, C={self.cameras}, 3, H, W], "
                             f"got {tuple(frames.shape)}")
        pixels = (frames[:, :, self.camera_indices].detach().float().clamp(0, 1) * 255).round().to(torch.uint8)
        images = list(pixels.flatten(0, 2).permute(0, 2, 3, 1).cpu().numpy())  # B * T_h * C' of (H, W, 3)
        processed = self.image_processor(images=images, return_tensors="pt")
        counts = self._image_token_counts(processed, len(images))
        per_obs = len(images) // len(frames)
        texts = []
        for b, (command, speed, accel) in enumerate(zip(obs.command.tolist(), obs.speed.tolist(),
                                                        obs.acceleration.tolist(), strict=True)):
            chat = self.tokenizer.apply_chat_template(self.messages(format_prompt(self.prompt_template, int(command),
                                                                                  speed, accel)),
                                                      tokenize=False, add_generation_prompt=True)
            texts.append(expand_images(chat, self.image_tokens, counts[b * per_obs:(b + 1) * per_obs]))
        tokens = self.tokenizer(texts, padding=True, add_special_tokens=False, return_tensors="pt")
        image_id = self.tokenizer.convert_tokens_to_ids(self.image_tokens.image_token)
        inputs = {"input_ids": tokens["input_ids"], "attention_mask": tokens["attention_mask"],
                  self.image_tokens.type_ids_key: (tokens["input_ids"] == image_id).long(),
                  **{k: v for k, v in processed.items() if k in ("pixel_values", "image_grid_thw")}}
        device = self.vocabulary.device
        return {k: v.to(device) for k, v in inputs.items()}

    def features(self, inputs: dict[str, Tensor]) -> Tensor:
        """``[B, D]`` float32 scene features of ``encode_inputs``' output: the backbone's pooled last hidden states."""
        inputs = dict(inputs)
        device = inputs["input_ids"].device
        pixel_dtype = next(self.backbone.parameters()).dtype
        inputs["pixel_values"] = inputs["pixel_values"].to(pixel_dtype)
        grad = torch.is_grad_enabled() and self.fine_tuning != "frozen"
        autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if self.bf16_autocast else nullcontext())
        with torch.set_grad_enabled(grad), autocast:
            hidden = self.backbone(**inputs, use_cache=False).last_hidden_state  # (B, L, D)
        return pool_hidden(hidden, inputs["attention_mask"], self.pooling).float()

    def forward(self, obs: Any) -> PlannerOutput:
        return self.heads(self.features(self.encode_inputs(obs)))
