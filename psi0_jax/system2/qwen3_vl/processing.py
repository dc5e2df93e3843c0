"""Host-side preprocessing that reproduces the reference Qwen3-VL processor.

Images: `smart_resize` to a multiple of patch_size * merge_size within [min_pixels,
max_pixels], rescale to [0, 1], normalise with the preprocessor's mean/std, duplicate the frame
to fill temporal_patch_size, and flatten patches in merge-block order (each 2x2 block's four
patches consecutive, channels-frames-rows-columns inside a patch), which is the order the
vision tower's merger and position tables assume. Resizing uses PIL's bicubic filter, as the
reference's PIL backend does; its torchvision backend resamples slightly differently, so only
images already at the target size are pixel-identical across backends.

Text: the chat template (the model directory's own when it ships one, else a built-in Qwen
template) is rendered with jinja2, each image placeholder expanded to one `<|image_pad|>` per
merged visual token, and tokenized with `tokenizers` from tokenizer.json.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import jinja2
import jinja2.sandbox
import numpy as np
from jaxtyping import Float, UInt8
from tokenizers import Tokenizer

from psi0_jax.system2.qwen3_vl import positions
from psi0_jax.system2.qwen3_vl.config import Qwen3VLConfig

IMAGE_PAD = "<|image_pad|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"

# Qwen's chat layout (<|im_start|>role\n ... <|im_end|>\n) with images as vision_start, one
# image_pad, vision_end. Used when the model directory has no template of its own.
DEFAULT_CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}"
    "{% endfor %}{% endif %}"
    "<|im_end|>\n"
    "{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


@dataclasses.dataclass(frozen=True)
class ImageProcessorConfig:
    patch_size: int = 16  # spatial patch side in pixels
    temporal_patch_size: int = 2  # frames per patch; a still image is repeated this many times
    merge_size: int = 2  # patches per side of one merged token
    min_pixels: int = 65_536  # smallest resized area (Qwen3-VL's `size.shortest_edge`, 256 x 256)
    max_pixels: int = 16_777_216  # largest resized area (`size.longest_edge`, 4096 x 4096)
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)  # per-channel mean after rescaling to [0, 1]
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)  # per-channel std after rescaling
    rescale_factor: float = 1 / 255  # uint8 -> [0, 1]

    @property
    def factor(self) -> int:
        return self.patch_size * self.merge_size

    @classmethod
    def from_file(cls, path: str | Path) -> ImageProcessorConfig:
        raw = json.loads(Path(path).read_text())
        size = raw.get("size") or {}
        # Both spellings exist: `size: {shortest_edge, longest_edge}` (areas) and min/max_pixels.
        min_pixels = raw.get("min_pixels", size.get("shortest_edge", size.get("min_pixels", cls.min_pixels)))
        max_pixels = raw.get("max_pixels", size.get("longest_edge", size.get("max_pixels", cls.max_pixels)))
        return cls(
            patch_size=raw.get("patch_size", cls.patch_size),
            temporal_patch_size=raw.get("temporal_patch_size", cls.temporal_patch_size),
            merge_size=raw.get("merge_size", cls.merge_size),
            min_pixels=int(min_pixels),
            max_pixels=int(max_pixels),
            image_mean=tuple(raw.get("image_mean", cls.image_mean)),
            image_std=tuple(raw.get("image_std", cls.image_std)),
            rescale_factor=raw.get("rescale_factor", cls.rescale_factor),
        )


def smart_resize(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """(height, width) rounded to multiples of `factor`, then scaled (keeping the aspect ratio as
    well as multiples allow) into [min_pixels, max_pixels]: down with floor, up with ceil, so the
    bound holds after rounding."""
    if height <= 0 or width <= 0:
        raise ValueError(f"image of zero size: {height}x{width}")
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"aspect ratio {max(height, width) / min(height, width):.1f} exceeds 200")
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def patchify(image: Float[np.ndarray, "c h w"], config: ImageProcessorConfig) -> Float[np.ndarray, "n d"]:
    """Channels-first image -> [grid_h * grid_w, C * T * p * p] in merge-block order."""
    c, h, w = image.shape
    p, m, t = config.patch_size, config.merge_size, config.temporal_patch_size
    gh, gw = h // p, w // p
    blocks = image.reshape(c, gh // m, m, p, gw // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)
    frames = np.broadcast_to(blocks[:, :, :, :, :, None], (*blocks.shape[:5], t, p, p))
    return frames.reshape(gh * gw, c * t * p * p)


class ProcessedImage(NamedTuple):
    pixel_values: Float[np.ndarray, "n d"]  # float32 patches, merge-block order
    grid_thw: tuple[int, int, int]  # (frames / T, rows, columns) of patches
    resized_hw: tuple[int, int]  # the size the image was resized to


def num_image_tokens(grid_thw: tuple[int, int, int], merge: int) -> int:
    t, h, w = grid_thw
    return t * (h // merge) * (w // merge)


def preprocess_image(image: UInt8[np.ndarray, "h w 3"], config: ImageProcessorConfig) -> ProcessedImage:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {image.shape}")
    height, width = image.shape[:2]
    rh, rw = smart_resize(height, width, config.factor, config.min_pixels, config.max_pixels)
    if (rh, rw) != (height, width):
        from PIL import Image  # only needed when the camera size is not already on the grid

        image = np.asarray(Image.fromarray(image.astype(np.uint8)).resize((rw, rh), Image.Resampling.BICUBIC))
    pixels = image.astype(np.float32) * np.float32(config.rescale_factor)
    mean = np.asarray(config.image_mean, np.float32)
    std = np.asarray(config.image_std, np.float32)
    pixels = ((pixels - mean) / std).transpose(2, 0, 1)
    patches = patchify(pixels, config)
    return ProcessedImage(patches.astype(np.float32), (1, rh // config.patch_size, rw // config.patch_size),
                          (rh, rw))


# --------------------------------------------------------------------------------------- text


def load_chat_template(model_dir: str | Path) -> str:
    """The directory's template: chat_template.jinja, chat_template.json, or tokenizer_config.json's
    `chat_template`; the built-in Qwen layout when none is there."""
    model_dir = Path(model_dir)
    if (model_dir / "chat_template.jinja").is_file():
        return (model_dir / "chat_template.jinja").read_text()
    for name in ("chat_template.json", "tokenizer_config.json"):
        path = model_dir / name
        if path.is_file():
            template = json.loads(path.read_text()).get("chat_template")
            if isinstance(template, str):
                return template
    return DEFAULT_CHAT_TEMPLATE


def render_chat(template: str, messages: list[dict[str, Any]], add_generation_prompt: bool = True) -> str:
    # Sandboxed, as transformers does: a template is data from a download, not trusted code.
    env = jinja2.sandbox.ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True,
                                                       undefined=jinja2.StrictUndefined)
    env.globals["raise_exception"] = _raise
    return env.from_string(template).render(messages=messages, add_generation_prompt=add_generation_prompt)


def _raise(message: str):
    raise jinja2.exceptions.TemplateError(message)


def instruction_messages(instruction: str, with_image: bool = True) -> list[dict[str, Any]]:
    content: list[dict[str, Any]] = [{"type": "image"}] if with_image else []
    return [{"role": "user", "content": [*content, {"type": "text", "text": instruction}]}]


class Qwen3VLProcessor:
    """Chat template + tokenizer + image processor of one model directory."""

    def __init__(self, tokenizer: Tokenizer, image_config: ImageProcessorConfig, chat_template: str,
                 model_config: Qwen3VLConfig):
        self.tokenizer = tokenizer
        self.image_config = image_config
        self.chat_template = chat_template
        self.model_config = model_config
        for token, expected in ((IMAGE_PAD, model_config.image_token_id),
                                (VISION_START, model_config.vision_start_token_id),
                                (VISION_END, model_config.vision_end_token_id)):
            found = tokenizer.token_to_id(token)
            if found != expected:
                raise ValueError(f"tokenizer maps {token} to {found}, config.json says {expected}")

    @classmethod
    def from_dir(cls, model_dir: str | Path, model_config: Qwen3VLConfig) -> Qwen3VLProcessor:
        model_dir = Path(model_dir)
        tokenizer_file = model_dir / "tokenizer.json"
        if not tokenizer_file.is_file():
            raise FileNotFoundError(f"{tokenizer_file} not found")
        pre = model_dir / "preprocessor_config.json"
        image_config = ImageProcessorConfig.from_file(pre) if pre.is_file() else ImageProcessorConfig()
        return cls(Tokenizer.from_file(str(tokenizer_file)), image_config, load_chat_template(model_dir),
                   model_config)

    def prompt(self, instruction: str, with_image: bool = True) -> str:
        return render_chat(self.chat_template, instruction_messages(instruction, with_image))

    def __call__(self, instruction: str, image: UInt8[np.ndarray, "h w 3"] | None = None,
                 max_length: int | None = None) -> dict[str, Any]:
        """input_ids [1, L], attention_mask, position_ids [3, 1, L], and pixel_values [1, N, D] with
        their grid_thw when an image is given."""
        text = self.prompt(instruction, with_image=image is not None)
        processed = None
        if image is not None:
            processed = preprocess_image(image, self.image_config)
            count = num_image_tokens(processed.grid_thw, self.image_config.merge_size)
            if text.count(IMAGE_PAD) != 1:
                found = text.count(IMAGE_PAD)
                raise ValueError(f"the chat template gave {found} image placeholders, expected 1")
            text = text.replace(IMAGE_PAD, IMAGE_PAD * count)
        ids = np.asarray([self.tokenizer.encode(text, add_special_tokens=False).ids], np.int64)
        limit = max_length or self.model_config.text.max_position_embeddings
        if ids.shape[1] > limit:
            raise ValueError(f"prompt has {ids.shape[1]} tokens, longer than the context of {limit}")
        grids = None if processed is None else np.asarray([processed.grid_thw])
        position_ids, _ = positions.mrope_position_ids(ids, self.model_config.image_token_id, grids,
                                                       self.image_config.merge_size)
        out: dict[str, Any] = {"input_ids": ids, "attention_mask": np.ones_like(ids, bool),
                               "position_ids": position_ids}
        if processed is not None:
            out["pixel_values"] = processed.pixel_values[None]
            out["grid_thw"] = processed.grid_thw
        return out
