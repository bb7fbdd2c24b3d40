"""ARCHITECTURE.md names real functions: every `module.name` in its tables imports."""

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "ARCHITECTURE.md").read_text(encoding="utf-8")
NAMES = sorted(set(re.findall(r"`((?:calib|fusion|planning)(?:\.\w+)+)`", DOC)))


def _resolve(dotted: str):
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_the_page_names_functions():
    assert len(NAMES) > 40


@pytest.mark.parametrize("dotted", NAMES)
def test_named_function_exists(dotted):
    assert _resolve(dotted) is not None
