"""System-2 feature sources: what turns an instruction into the context tokens System-1 reads.

Psi-0 feeds System-1 the hidden states of a frozen VLM. Until one is wired in, the built-in
`TextProjectionFeatures` is an honest stand-in: each lowercase word becomes a fixed random
Gaussian vector, so instructions that share words share tokens and different instructions give
different ones, with no pretrained semantics and no image. Any object with the `FeatureSource`
shape (a VLM wrapper included) can replace it.

Word vectors are seeded by a cryptographic hash of (seed, word), never Python's `hash`, which is
salted per process: the same word maps to the same vector in every process and on every host,
so data-parallel workers and a resumed run agree.
"""

from __future__ import annotations

import hashlib
import re
import threading
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from jaxtyping import Bool, Float

_WORD = re.compile(r"[a-z0-9]+")
# An instruction with no words still gets one valid token: attention over a context whose mask
# is all False has no defined result.
EMPTY_TOKEN = "<empty>"


class ContextFeatures(NamedTuple):
    """Context tokens for one instruction (unpacks as `tokens, mask = source(text)`)."""

    tokens: Float[np.ndarray, "N C"]  # float32; zero rows where mask is False
    mask: Bool[np.ndarray, " N"]  # True on real tokens, False on padding


@runtime_checkable
class FeatureSource(Protocol):
    """Anything that maps an instruction to a fixed number of fixed-width context tokens."""

    name: str
    num_tokens: int
    feature_dim: int

    def __call__(self, instruction: str) -> ContextFeatures: ...


def tokenize(instruction: str) -> list[str]:
    """Lowercase alphanumeric words; punctuation separates words and is dropped."""
    return _WORD.findall(instruction.lower())


class TextProjectionFeatures:
    """One token per word (the first `num_tokens` words), each a hashed-seed Gaussian vector
    scaled to unit RMS; later positions are zero padding with mask False."""

    name = "text_projection"

    def __init__(self, num_tokens: int, feature_dim: int, seed: int = 0):
        if num_tokens <= 0 or feature_dim <= 0:
            raise ValueError(
                f"num_tokens and feature_dim must be positive, got {num_tokens}, {feature_dim}"
            )
        self.num_tokens = num_tokens
        self.feature_dim = feature_dim
        self.seed = seed
        self._cache: dict[str, ContextFeatures] = {}
        self._lock = threading.Lock()  # the loader may call from a thread pool

    def word_vector(self, word: str) -> Float[np.ndarray, " C"]:
        digest = hashlib.blake2b(f"{self.seed}\x00{word}".encode(), digest_size=16).digest()
        rng = np.random.default_rng(int.from_bytes(digest, "little"))
        vector = rng.standard_normal(self.feature_dim)
        # Unit RMS per token keeps the context on the scale a layer norm would produce.
        return (vector / np.sqrt(np.mean(vector**2))).astype(np.float32)

    def __call__(self, instruction: str) -> ContextFeatures:
        with self._lock:
            cached = self._cache.get(instruction)
        if cached is not None:
            return cached
        words = tokenize(instruction)[: self.num_tokens] or [EMPTY_TOKEN]
        tokens = np.zeros((self.num_tokens, self.feature_dim), np.float32)
        mask = np.zeros(self.num_tokens, bool)
        for i, word in enumerate(words):
            tokens[i] = self.word_vector(word)
            mask[i] = True
        # Read-only: the cached arrays are shared by every batch that uses this instruction.
        tokens.setflags(write=False)
        mask.setflags(write=False)
        features = ContextFeatures(tokens, mask)
        with self._lock:
            self._cache.setdefault(instruction, features)
        return features


FEATURE_SOURCES = {TextProjectionFeatures.name: TextProjectionFeatures}


def make_feature_source(name: str, num_tokens: int, feature_dim: int, seed: int = 0):
    """Build a built-in feature source by the name used in `DataConfig.feature_source`."""
    if name not in FEATURE_SOURCES:
        raise KeyError(f"unknown feature source {name!r}; known: {sorted(FEATURE_SOURCES)}")
    return FEATURE_SOURCES[name](num_tokens=num_tokens, feature_dim=feature_dim, seed=seed)
