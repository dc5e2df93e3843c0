from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from psi0_jax.system2.text_features import (
    FeatureSource,
    TextProjectionFeatures,
    make_feature_source,
    tokenize,
)

TEXT = "Pick up the cup with the LEFT hand."


def test_shapes_mask_and_scale():
    source = TextProjectionFeatures(num_tokens=12, feature_dim=32, seed=0)
    assert isinstance(source, FeatureSource)
    tokens, mask = source(TEXT)
    assert tokens.shape == (12, 32) and tokens.dtype == np.float32
    assert mask.shape == (12,) and mask.dtype == bool
    assert tokenize(TEXT) == ["pick", "up", "the", "cup", "with", "the", "left", "hand"]
    assert mask.tolist() == [True] * 8 + [False] * 4
    np.testing.assert_allclose(np.sqrt(np.mean(tokens[:8] ** 2, axis=-1)), 1.0, rtol=1e-5)
    assert not tokens[8:].any()
    # A repeated word is the same token; case and punctuation do not matter.
    np.testing.assert_array_equal(tokens[2], tokens[5])
    np.testing.assert_array_equal(source("pick up the cup with the left hand")[0], tokens)


def test_truncation_and_empty_instruction():
    source = TextProjectionFeatures(num_tokens=3, feature_dim=8)
    tokens, mask = source(TEXT)
    assert mask.all()
    np.testing.assert_array_equal(tokens, TextProjectionFeatures(8, 8)(TEXT)[0][:3])
    _, empty_mask = source("  ...  ")
    assert empty_mask.tolist() == [True, False, False]  # never an all-masked context


def test_deterministic_cached_and_distinct():
    a = TextProjectionFeatures(8, 16, seed=0)
    b = TextProjectionFeatures(8, 16, seed=0)
    assert a(TEXT) is a(TEXT)  # cached per instruction
    np.testing.assert_array_equal(a(TEXT).tokens, b(TEXT).tokens)
    with pytest.raises(ValueError):
        a(TEXT).tokens[0, 0] = 1.0  # cached arrays are read-only
    other = a("pour water into the glass")
    assert not np.array_equal(a(TEXT).tokens, other.tokens)
    assert not np.array_equal(a(TEXT).tokens, TextProjectionFeatures(8, 16, seed=1)(TEXT).tokens)
    assert isinstance(make_feature_source("text_projection", 8, 16), TextProjectionFeatures)
    with pytest.raises(KeyError, match="text_projection"):
        make_feature_source("qwen", 8, 16)


def _digest(tokens: np.ndarray) -> str:
    return hashlib.sha256(tokens.tobytes()).hexdigest()


def test_same_tokens_in_another_process():
    # Python's str hash is salted per process; the word vectors must not depend on it.
    code = (
        "import hashlib; from psi0_jax.system2.text_features import TextProjectionFeatures as T;"
        f"print(hashlib.sha256(T(8, 16, seed=0)({TEXT!r}).tokens.tobytes()).hexdigest())"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, cwd=os.path.dirname(os.path.dirname(os.path.dirname(
                             os.path.abspath(__file__)))))
    assert out.stdout.strip() == _digest(TextProjectionFeatures(8, 16, seed=0)(TEXT).tokens)
