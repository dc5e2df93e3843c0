"""psi0_jax: a three-tier humanoid loco-manipulation system trained end to end in JAX/MJX."""

__version__ = "0.1.0"
