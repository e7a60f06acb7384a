"""The code hash that names cached datasets and reference drives follows the code, not its prose."""
from __future__ import annotations

from a2maml.data.generate import code_digest, simulator_code_hash

CODE = '''"""Module docstring."""
import math


def area(r):
    """Docstring."""
    # a comment
    return math.pi * r ** 2
'''


def _digest(tmp_path, text: str, name: str = "m.py") -> str:
    path = tmp_path / name
    path.write_text(text)
    return code_digest([path])


def test_comments_docstrings_and_blank_lines_do_not_change_it(tmp_path):
    base = _digest(tmp_path, CODE)
    prose = CODE.replace("Module docstring.", "Another text.").replace("# a comment", "# other words\n\n")
    assert _digest(tmp_path, prose) == base
    assert _digest(tmp_path, CODE.replace('    """Docstring."""\n', "")) == base


def test_a_change_to_the_code_changes_it(tmp_path):
    base = _digest(tmp_path, CODE)
    assert _digest(tmp_path, CODE.replace("r ** 2", "r ** 3")) != base
    assert _digest(tmp_path, CODE.replace("math.pi", "3.14")) != base
    assert _digest(tmp_path, CODE + "\nX = 1\n") != base


def test_the_simulator_hash_is_stable_and_short():
    assert simulator_code_hash() == simulator_code_hash() and len(simulator_code_hash()) == 12
