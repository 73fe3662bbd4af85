"""folders: one verify vocabulary for every folder format (banks and splits alike)."""

from __future__ import annotations

import pytest

from folders import VERIFY_LEVELS, check_verify
from memory_bank import MemoryBank
from scenes.split import open_split


def test_one_verify_vocabulary_for_banks_and_splits(tmp_path):
    assert VERIFY_LEVELS == ("full", "size", "none")
    assert [check_verify(level) for level in VERIFY_LEVELS] == list(VERIFY_LEVELS)
    message = "verify must be 'full', 'size' or 'none', got 'fast'"
    for opener in (MemoryBank.load, open_split):
        with pytest.raises(ValueError, match=message):
            opener(tmp_path, verify="fast")
