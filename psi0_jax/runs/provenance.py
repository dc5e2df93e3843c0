"""Which code produced an artefact: the git revision recorded in checkpoints and exports."""

from __future__ import annotations

import os
import subprocess

# Launchers that run from a copy of the tree without its .git (a remote machine, a container)
# name the revision they copied in this variable.
REVISION_ENV = "PSI0_JAX_GIT_REVISION"


def git_revision() -> str:
    """The commit of the source tree this package runs from, "+dirty" when tracked files differ
    from it, or "unknown" outside a git checkout."""
    if os.environ.get(REVISION_ENV):
        return os.environ[REVISION_ENV]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()

    try:
        revision = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return revision + ("+dirty" if dirty else "")
