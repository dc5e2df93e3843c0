"""Shipped System-0 policies are found by name; anything else must be a directory."""

from __future__ import annotations

import re

import pytest

from psi0_jax.runs import provenance
from psi0_jax.runs.checkpoints import CheckpointError
from psi0_jax.system0 import checkpoint


def test_names_resolve_into_the_shipped_folder_and_unknown_ones_are_refused(tmp_path,
                                                                          monkeypatch):
    (tmp_path / "g1_test").mkdir()
    (tmp_path / ".partial").mkdir()  # half-written exports are not offered
    monkeypatch.setattr(checkpoint, "SHIPPED_POLICIES_DIR", str(tmp_path))
    assert checkpoint.shipped_policies() == ("g1_test",)
    assert checkpoint.policy_path("g1_test") == str(tmp_path / "g1_test")
    run_dir = tmp_path.parent / f"{tmp_path.name}_runs" / "mine"
    run_dir.mkdir(parents=True)
    assert checkpoint.policy_path(str(run_dir)) == str(run_dir)
    with pytest.raises(CheckpointError, match=r"'g1_tset' is neither.*\['g1_test'\]"):
        checkpoint.restore_policy("g1_tset")


def test_git_revision_names_the_commit_or_the_launchers_copy(monkeypatch):
    monkeypatch.delenv(provenance.REVISION_ENV, raising=False)
    revision = provenance.git_revision()
    assert revision == "unknown" or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", revision)
    monkeypatch.setenv(provenance.REVISION_ENV, "0123abc")
    assert provenance.git_revision() == "0123abc"
