"""FAST action tokens: the DCT against its definition, the round-trip error bound, save/load, the
LM-vocabulary mapping and the token-count report."""

import numpy as np
import pytest
import scipy.fft

from psi0_jax.system2 import fast

T, D = 16, 6


def smooth_chunks(count, seed=0):
    """Chunks of low-frequency motion within about [-1, 1], like normalised actions."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)[None, :, None]
    phase, freq = rng.uniform(0, 2 * np.pi, (2, count, 1, D))
    amplitude = rng.uniform(0.2, 0.8, (count, 1, D))
    return (amplitude * np.sin(2 * np.pi * (0.3 + freq / 6) * t + phase)).astype(np.float32)


@pytest.fixture(scope="module")
def fitted():
    chunks = smooth_chunks(200)
    return chunks, fast.FastTokenizer.fit(chunks, fast.FastConfig(chunk_len=T, action_dim=D,
                                                                  scale=10.0, vocab_size=200))


def test_dct_is_orthonormal_dct2():
    x = np.random.default_rng(0).standard_normal((T, D))
    n = np.arange(T)
    # The textbook DCT-II with orthonormal scaling, element by element.
    want = np.array([[np.sum(x[:, d] * np.cos(np.pi * (n + 0.5) * k / T)) for d in range(D)]
                     for k in range(T)]) * np.sqrt(2 / T)
    want[0] /= np.sqrt(2)
    np.testing.assert_allclose(fast.dct(x), want, atol=1e-12)
    np.testing.assert_allclose(fast.idct(fast.dct(x)), x, atol=1e-12)
    np.testing.assert_allclose(fast.dct(x), scipy.fft.dct(x, type=2, norm="ortho", axis=0), atol=1e-12)


def test_round_trip_within_the_bound(fitted):
    chunks, tokenizer = fitted
    max_abs, l2 = tokenizer.error_bound()
    held_out = smooth_chunks(50, seed=1)
    inside = [c for c in held_out
              if tokenizer.config.min_coefficient <= fast.quantise(c, 10.0).min()
              and fast.quantise(c, 10.0).max() <= tokenizer.config.max_coefficient]
    for chunk in list(chunks[:50]) + inside:
        ids = tokenizer.encode(chunk)
        assert all(0 <= i < tokenizer.vocab_size for i in ids)
        decoded, ok = tokenizer.decode(ids)
        assert ok
        error = decoded - chunk
        assert np.abs(error).max() <= max_abs + 1e-6
        assert np.linalg.norm(error) <= l2 + 1e-6
    # The bound is not vacuous: a finer scale gives a proportionally smaller error.
    assert max_abs == pytest.approx(0.5 * np.sqrt(T) / 10.0)


def test_bpe_compresses_and_report(fitted):
    chunks, tokenizer = fitted
    report = fast.token_count_report(tokenizer, chunks)
    assert report["values_per_chunk"] == T * D
    assert report["tokens_mean"] < T * D / 2  # the zero runs after the low frequencies merge
    assert report["compression"] > 2 and report["tokens_max"] >= report["tokens_p95"]


def test_malformed_ids_decode_flagged(fitted):
    _, tokenizer = fitted
    ids = tokenizer.encode(smooth_chunks(1, seed=2)[0])
    chunk, ok = tokenizer.decode(ids[:-1] if len(ids) > 1 else [])
    assert chunk.shape == (T, D) and not ok
    assert not tokenizer.decode([tokenizer.vocab_size + 5])[1]


def test_save_load(tmp_path, fitted):
    chunks, tokenizer = fitted
    tokenizer.save(tmp_path / "fast")
    loaded = fast.FastTokenizer.load(tmp_path / "fast")
    assert loaded.config == tokenizer.config
    assert loaded.encode(chunks[3]) == tokenizer.encode(chunks[3])
    with pytest.raises(FileNotFoundError, match="fast_config.json"):
        fast.FastTokenizer.load(tmp_path)


def test_lm_vocab_tail_mapping():
    ids = np.arange(10)
    lm = fast.to_lm_ids(ids, 512, 8)
    assert lm[0] == 503 and lm[-1] == 494
    np.testing.assert_array_equal(fast.from_lm_ids(lm, 512, 8), ids)
    fast.check_lm_vocab(100, 512, 8, reserved_below=128)
    with pytest.raises(ValueError, match="below the text ids"):
        fast.check_lm_vocab(400, 512, 8, reserved_below=128)


def test_fit_rejects_bad_input():
    config = fast.FastConfig(chunk_len=T, action_dim=D)
    with pytest.raises(ValueError, match=r"chunks \[M, 16, 6\]"):
        fast.FastTokenizer.fit(np.zeros((4, T, D + 1)), config)
    bad = smooth_chunks(4)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fast.FastTokenizer.fit(bad, config)
    with pytest.raises(ValueError, match="vocab_size 4"):
        fast.FastTokenizer.fit(smooth_chunks(20), fast.FastConfig(chunk_len=T, action_dim=D,
                                                                  vocab_size=4))
