"""The examples of docs/solvers.md run as written: each ```python block is executed in a fresh
namespace and its own asserts (closed forms of the simulators) must hold."""
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "solvers.md"


def _blocks():
    text = DOC.read_text()
    heads = [(m.start(), m.group(1)) for m in re.finditer(r"^## (.+)$", text, re.M)]
    out = []
    for m in re.finditer(r"```python\n(.*?)```", text, re.S):
        title = [h for pos, h in heads if pos < m.start()][-1]
        out.append(pytest.param(m.group(1), id=title.split(" (")[0].replace(" ", "-")))
    return out


def test_every_solver_has_an_example():
    assert len(_blocks()) == 3


@pytest.mark.parametrize("code", _blocks())
def test_solver_example_runs(code):
    exec(compile(code, str(DOC), "exec"), {"__name__": "solver_docs_example"})
