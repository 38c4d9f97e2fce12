"""Shared fixtures: every test writes into its own temporary cache, never the real one."""

from __future__ import annotations

import os
import warnings

import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SAPA_EVAL_DATA", str(tmp_path / "eval-data"))
    monkeypatch.setenv("SAPA_EVAL_CHECKSUMS", str(tmp_path / "datasets.sha256"))
    yield


@pytest.fixture
def pendulum_data(tmp_path):
    """A small Pendulum-v1 medium-expert dataset (1000 + 1000 transitions) and its D_E."""
    from eval import make_datasets

    out = tmp_path / "datasets"
    out.mkdir()
    return make_datasets.ensure("Pendulum-v1", 1000, 0, out_dir=out, checksums=tmp_path / "sums.sha256")


def filter_binary():
    from eval.paths import find_filter_binary

    return find_filter_binary(build=False)


def needs_filter():
    b = filter_binary()
    return pytest.mark.skipif(
        b is None,
        reason="sapa-filter binary not found: set SAPA_FILTER_BIN or build it into "
               f"$CARGO_TARGET_DIR/{{release,debug}} (CARGO_TARGET_DIR={os.environ.get('CARGO_TARGET_DIR', '~/.cache/sapa-filter/target')})",
    )
