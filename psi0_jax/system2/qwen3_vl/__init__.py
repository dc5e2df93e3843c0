"""Qwen3-VL in JAX: config, forward pass, Hugging Face weights and preprocessing (System-2)."""
