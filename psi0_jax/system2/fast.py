"""FAST action tokens (pi0-FAST): an action chunk as a short sequence of language-model ids.

Encoding a chunk [T, D] (normalised actions, roughly within [-1, 1]):
1. a type-II orthonormal DCT over time, separately per action dimension: smooth motion puts its
   energy in the first few coefficients and the rest are near zero;
2. scale and round to integers (`scale` sets the precision: a coefficient's error is at most
   0.5 / scale, and since the inverse DCT is orthonormal a chunk's L2 error is at most
   0.5 * sqrt(T * D) / scale), clipped to the integer range seen when fitting;
3. the integers, frequency-major (all dimensions' first coefficient, then the second, ...), as
   one character each, compressed by a BPE trained with `tokenizers` on the dataset's chunks:
   the runs of zeros that follow the low frequencies become a few tokens.
Decoding inverts each step; a sequence whose coefficients do not come out as exactly T * D (a
model can generate anything) is zero-padded or cut, and flagged.

Language-model ids: FAST token t becomes id `lm_vocab_size - 1 - skip_tokens - t`, counting down
from the vocabulary's tail as pi0-FAST does, so the action tokens reuse the rarely used last rows
of a pretrained embedding table and leave the text ids alone; `skip_tokens` keeps the very last
rows (special tokens) out of it.

Saved as a folder: `fast_config.json` (shapes, scale, integer range, vocabulary) and
`tokenizer.json` (the BPE).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Int
from tokenizers import Tokenizer, models, trainers

CONFIG_FILE = "fast_config.json"
TOKENIZER_FILE = "tokenizer.json"
# Integer k is written as chr(CHAR_BASE + k - min_coefficient): CJK code points, far from the
# whitespace and control characters a tokenizer might normalise.
CHAR_BASE = 0x4E00


@dataclasses.dataclass(frozen=True)
class FastConfig:
    """How chunks become FAST tokens; fitted values are filled in by `fit`."""

    chunk_len: int = 16  # T: actions per chunk
    action_dim: int = 48  # D: dimensions per action (the layout's, without padding)
    scale: float = 10.0  # DCT coefficients are multiplied by this before rounding (pi0-FAST: 10)
    vocab_size: int = 256  # BPE vocabulary, the single-coefficient alphabet included
    min_coefficient: int = 0  # smallest rounded coefficient seen when fitting (set by fit)
    max_coefficient: int = 0  # largest (set by fit); values outside are clipped

    @property
    def alphabet_size(self) -> int:
        return self.max_coefficient - self.min_coefficient + 1


def dct_matrix(length: int) -> Float[np.ndarray, "K N"]:
    """Orthonormal DCT-II: row k is sqrt(2/N) cos(pi (n + 1/2) k / N), row 0 scaled by
    1/sqrt(2) (scipy.fft.dct(..., type=2, norm='ortho')); its transpose is the inverse."""
    n = np.arange(length)
    matrix = np.sqrt(2.0 / length) * np.cos(np.pi * (n[None] + 0.5) * n[:, None] / length)
    matrix[0] /= np.sqrt(2.0)
    return matrix


def dct(chunks: Float[np.ndarray, "... T D"]) -> Float[np.ndarray, "... T D"]:
    return np.einsum("kt,...td->...kd", dct_matrix(chunks.shape[-2]), chunks)


def idct(coefficients: Float[np.ndarray, "... T D"]) -> Float[np.ndarray, "... T D"]:
    return np.einsum("kt,...kd->...td", dct_matrix(coefficients.shape[-2]), coefficients)


def quantise(chunks: Float[np.ndarray, "... T D"], scale: float) -> Int[np.ndarray, "... T D"]:
    return np.round(dct(np.asarray(chunks, np.float64)) * scale).astype(np.int64)


def _to_text(coefficients: Int[np.ndarray, "T D"], config: FastConfig) -> str:
    clipped = np.clip(coefficients, config.min_coefficient, config.max_coefficient)
    return "".join(chr(CHAR_BASE + int(v) - config.min_coefficient) for v in clipped.reshape(-1))


class FastTokenizer:
    """A fitted FAST tokenizer: chunks [T, D] <-> FAST token ids in [0, vocab_size)."""

    def __init__(self, config: FastConfig, bpe: Tokenizer):
        self.config = config
        self.bpe = bpe
        self.vocab_size = bpe.get_vocab_size()

    # ----------------------------------------------------------------------------- fitting

    @classmethod
    def fit(cls, chunks: Float[np.ndarray, "M T D"], config: FastConfig) -> FastTokenizer:
        """Fit the integer range and the BPE on a dataset's (normalised) chunks."""
        chunks = np.asarray(chunks)
        if chunks.ndim != 3 or chunks.shape[1:] != (config.chunk_len, config.action_dim):
            raise ValueError(f"FAST fit needs chunks [M, {config.chunk_len}, {config.action_dim}], "
                             f"got {chunks.shape}")
        if not np.isfinite(chunks).all():
            raise ValueError("FAST fit: chunks contain NaN or inf")
        coefficients = quantise(chunks, config.scale)
        config = dataclasses.replace(config, min_coefficient=int(coefficients.min()),
                                     max_coefficient=int(coefficients.max()))
        if config.alphabet_size > config.vocab_size:
            raise ValueError(f"FAST vocab_size {config.vocab_size} is smaller than the "
                             f"{config.alphabet_size} distinct coefficients at scale "
                             f"{config.scale}; raise vocab_size or lower scale")
        alphabet = [chr(CHAR_BASE + k) for k in range(config.alphabet_size)]
        bpe = Tokenizer(models.BPE())
        # No pre-tokenizer and no normaliser: a chunk's string is one word, merged freely.
        trainer = trainers.BpeTrainer(vocab_size=config.vocab_size, initial_alphabet=alphabet,
                                      show_progress=False, max_token_length=1_000)
        bpe.train_from_iterator((_to_text(c, config) for c in coefficients), trainer)
        return cls(config, bpe)

    # ------------------------------------------------------------------------- (de)coding

    def encode(self, chunk: Float[np.ndarray, "T D"]) -> list[int]:
        chunk = np.asarray(chunk)
        expected = (self.config.chunk_len, self.config.action_dim)
        if chunk.shape != expected:
            raise ValueError(f"FAST encode needs a chunk {list(expected)}, got {list(chunk.shape)}")
        return self.bpe.encode(_to_text(quantise(chunk, self.config.scale), self.config)).ids

    def encode_batch(self, chunks: Float[np.ndarray, "M T D"]) -> list[list[int]]:
        return [self.encode(c) for c in chunks]

    def decode(self, ids: Iterable[int]) -> tuple[Float[np.ndarray, "T D"], bool]:
        """(chunk, well_formed): well_formed is False when the ids held other than T * D
        coefficients (they are then cut or zero-padded) or ids outside the vocabulary."""
        config = self.config
        pieces, ok = [], True
        for token_id in ids:
            token = self.bpe.id_to_token(int(token_id))
            if token is None:
                ok = False
                continue
            pieces.append(token)
        values = np.array([ord(ch) - CHAR_BASE + config.min_coefficient for ch in "".join(pieces)],
                          np.float64)
        size = config.chunk_len * config.action_dim
        if values.size != size:
            ok = False
            values = np.pad(values[:size], (0, max(0, size - values.size)))
        coefficients = values.reshape(config.chunk_len, config.action_dim) / config.scale
        return idct(coefficients).astype(np.float32), ok

    def error_bound(self) -> tuple[float, float]:
        """(max abs per element, L2 per chunk) of the rounding error, for chunks whose
        coefficients lie in the fitted range: 0.5 / scale per coefficient through an orthonormal
        inverse (a column of the DCT has unit norm, so one element sums at most sqrt(T) errors)."""
        half = 0.5 / self.config.scale
        return (half * np.sqrt(self.config.chunk_len),
                half * np.sqrt(self.config.chunk_len * self.config.action_dim))

    # --------------------------------------------------------------------------- storage

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.bpe.save(str(directory / TOKENIZER_FILE))
        (directory / CONFIG_FILE).write_text(json.dumps(dataclasses.asdict(self.config), indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> FastTokenizer:
        directory = Path(directory)
        for name in (CONFIG_FILE, TOKENIZER_FILE):
            if not (directory / name).is_file():
                raise FileNotFoundError(f"{directory / name} not found (a FAST tokenizer folder "
                                        f"holds {CONFIG_FILE} and {TOKENIZER_FILE})")
        raw = json.loads((directory / CONFIG_FILE).read_text())
        known = {f.name for f in dataclasses.fields(FastConfig)}
        if set(raw) - known:
            raise ValueError(f"{directory / CONFIG_FILE}: unknown fields {sorted(set(raw) - known)}")
        return cls(FastConfig(**raw), Tokenizer.from_file(str(directory / TOKENIZER_FILE)))


# ------------------------------------------------------------------ language-model vocabulary


def check_lm_vocab(fast_vocab_size: int, lm_vocab_size: int, skip_tokens: int,
                   reserved_below: int) -> None:
    """The action ids [lm - skip - fast, lm - skip) must not reach the text ids below
    `reserved_below` (the text tokenizer's largest id + 1)."""
    lowest = lm_vocab_size - skip_tokens - fast_vocab_size
    if lowest < reserved_below:
        raise ValueError(f"{fast_vocab_size} FAST tokens at the tail of a {lm_vocab_size}-id "
                         f"vocabulary (skipping {skip_tokens}) start at id {lowest}, below the "
                         f"text ids' end {reserved_below}; enlarge the LM vocabulary or shrink "
                         "the FAST vocabulary")


def to_lm_ids(fast_ids, lm_vocab_size: int, skip_tokens: int):
    """FAST token t -> LM id lm_vocab_size - 1 - skip_tokens - t (numpy or jax arrays)."""
    return lm_vocab_size - 1 - skip_tokens - fast_ids


def from_lm_ids(lm_ids, lm_vocab_size: int, skip_tokens: int):
    return lm_vocab_size - 1 - skip_tokens - lm_ids


def token_count_report(tokenizer: FastTokenizer, chunks: Float[np.ndarray, "M T D"]) -> dict[str, Any]:
    """FAST tokens per chunk (mean, percentiles, max) and the compression against T * D values."""
    counts = np.array([len(ids) for ids in tokenizer.encode_batch(chunks)])
    values = tokenizer.config.chunk_len * tokenizer.config.action_dim
    return {
        "chunks": int(counts.size),
        "values_per_chunk": values,
        "tokens_mean": float(counts.mean()),
        "tokens_p50": float(np.percentile(counts, 50)),
        "tokens_p95": float(np.percentile(counts, 95)),
        "tokens_max": int(counts.max()),
        "compression": float(values / counts.mean()),
        "vocab_size": tokenizer.vocab_size,
        "scale": tokenizer.config.scale,
    }
