"""psi0_jax: a three-tier humanoid loco-manipulation system trained end to end in JAX/MJX."""

import os

# XLA's CPU thread pool is sized from PJRT_NPROC when jax creates its CPU client (by default one
# thread per core). MJX factors mass matrices and Newton Hessians with jaxlib's batched LAPACK
# Cholesky, which hands batch tasks to that same pool and blocks its thread until they finish;
# with 2 threads both can end up blocked so, and a G1 rollout of 32 or more worlds hangs for
# good (docs/ppo_vs_brax.md, "A hang on 2-core CPUs"). At least 8 threads leave others free to
# run the tasks; machines with more cores keep one per core. Set here, on import, because every
# entry point imports the package before its first jax computation; an explicit PJRT_NPROC wins.
MIN_CPU_POOL_THREADS = 8
os.environ.setdefault("PJRT_NPROC", str(max(MIN_CPU_POOL_THREADS, os.cpu_count() or 1)))

__version__ = "0.1.0"
