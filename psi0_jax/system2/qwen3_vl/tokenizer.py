"""An offline tokenizer for the `tiny` preset: one id per character, Qwen's special tokens on top.

Qwen's own tokenizer.json (151k BPE entries) is not available offline, and the `tiny` preset's
128-row embedding table could not hold it anyway. A character vocabulary fits in the ids below
the preset's vision specials (120..123), needs no training, and gives every instruction the same
ids in every process. The chat specials take the ids after the vision ones, so the preset's
config needs no change.
"""

from __future__ import annotations

import string

from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers

from psi0_jax.system2.qwen3_vl.config import Qwen3VLConfig

UNKNOWN = "<unk>"
PAD = "<|endoftext|>"
# Characters an instruction or the chat template uses; everything else becomes <unk>.
CHARACTERS = string.ascii_lowercase + string.digits + " \n.,;:!?'\"-_()/+*=#%&<>[]|@"


def tiny_tokenizer(config: Qwen3VLConfig) -> Tokenizer:
    """Character-level tokenizer whose special ids are the ones `config` names."""
    vocab = {UNKNOWN: 0}
    for char in CHARACTERS:
        vocab.setdefault(char, len(vocab))
    specials = {
        "<|image_pad|>": config.image_token_id,
        "<|video_pad|>": config.video_token_id,
        "<|vision_start|>": config.vision_start_token_id,
        "<|vision_end|>": config.vision_end_token_id,
    }
    # The chat specials go right after the largest vision special id.
    following = max(specials.values()) + 1
    for offset, token in enumerate(("<|im_start|>", "<|im_end|>", PAD)):
        specials[token] = following + offset
    lowest_special = min(specials.values())
    if len(vocab) > lowest_special:
        raise ValueError(f"{len(vocab)} characters do not fit below the special id {lowest_special}")
    if max(specials.values()) >= config.text.vocab_size:
        raise ValueError(f"special ids up to {max(specials.values())} exceed the vocabulary of "
                         f"{config.text.vocab_size}")
    tokenizer = Tokenizer(models.WordLevel({**vocab, **specials}, unk_token=UNKNOWN))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    # Specials are matched before splitting, so "<|im_start|>" stays one token.
    tokenizer.add_special_tokens(list(specials))
    return tokenizer
