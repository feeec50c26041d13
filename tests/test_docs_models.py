"""The whole-model examples of docs/modeling-language.md and docs/families.md run.

Every ```python block that starts with ``import fabdsl as fd`` and builds ``model`` is
executed and compiled, so the documented declarations stay runnable."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import fabdsl as fd
from fabdsl.compiler.model import compile_model

PAGES = ["docs/modeling-language.md", "docs/families.md"]
BLOCKS = [(page, i, m.group(1)) for page in PAGES
          for i, m in enumerate(re.finditer(r"```python\n(.*?)```", Path(page).read_text(),
                                            re.S))
          if m.group(1).startswith("import fabdsl as fd") and "model = fd.Model(" in m.group(1)]


def test_the_pages_have_whole_model_examples():
    assert len(BLOCKS) >= 8


@pytest.mark.parametrize("page, i, code", BLOCKS, ids=[f"{p}#{i}" for p, i, _ in BLOCKS])
def test_a_documented_model_compiles(page, i, code):
    namespace = {"fd": fd}
    exec(compile(code, f"{page} block {i}", "exec"), namespace)
    compiled = compile_model(namespace["model"])
    assert compiled.describe()
