"""Shared test fixtures: where the real recordings live (CI keeps ../shared/data beside the checkout)."""

import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_dir() -> pathlib.Path:
    if not DATA.is_dir():
        pytest.fail(f"real recordings not found at {DATA} (CI keeps ../shared/data beside the checkout)")
    return DATA
