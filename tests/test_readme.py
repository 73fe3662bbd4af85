"""The README's module example runs as written and computes what it claims."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parent.parent / "README.md"
SECTION = "## The module API"


def module_api_blocks() -> list[str]:
    """The ```python blocks between the module API heading and the next `## ` heading."""
    text = README.read_text()
    start = text.index(SECTION) + len(SECTION)
    following = re.search(r"^## ", text[start:], flags=re.MULTILINE)
    section = text[start : start + following.start()] if following else text[start:]
    return re.findall(r"```python\n(.*?)```", section, flags=re.DOTALL)


def test_module_api_example_runs_and_its_numbers_hold():
    blocks = module_api_blocks()
    assert blocks, f"no python block under {SECTION!r} in README.md"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["S_out"].shape == (2, 65, 256)
    np.testing.assert_array_equal(np.asarray(namespace["aux"]["valid_priors"]), [20, 12])
    gate = np.asarray(namespace["aux"]["gate_mean"])
    np.testing.assert_allclose(gate, 1 / (1 + np.exp(2.0)), atol=0.02)  # "~0.12"
    assert namespace["params"].config == namespace["config"]
