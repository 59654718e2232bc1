"""Shared fixtures. Helpers that tests import by name are in ``helpers.py``."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from helpers import TEST_THREADS


@pytest.fixture(autouse=True)
def torch_threads():
    """Every test starts with ``TEST_THREADS`` torch threads, whatever the one before it set."""
    torch.set_num_threads(TEST_THREADS)
    yield


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    """One data folder for the session, so the tiny synthetic set is generated once."""
    return tmp_path_factory.mktemp("data")
