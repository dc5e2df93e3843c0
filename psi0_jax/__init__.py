"""psi0_jax: a three-tier humanoid loco-manipulation system trained end to end in JAX/MJX.

Importing the package sets nothing in the process: entry points call
`psi0_jax.runs.cli.configure_process()` before their first JAX computation.

MuJoCo's MJX is imported here once, with its standard output captured: mujoco-mjx 3.17 prints
"Failed to import warp" lines from its optional Warp backend on import, which concern no user
of the JAX backend. Every later `from mujoco import mjx` (ours, brax's) finds it imported.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    import mujoco.mjx  # noqa: F401

__version__ = "0.1.0"
