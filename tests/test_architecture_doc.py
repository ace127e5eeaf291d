"""docs/architecture.md covers every module of the package (issue 14: a newcomer finds each file there)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "whap_console"


def test_every_module_is_named_in_the_architecture_document():
    doc = (ROOT / "docs" / "architecture.md").read_text()
    named = set(re.findall(r"`([\w/.]+\.py)`", doc))  # `file.py` or `dir/file.py`, as the document writes them
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "__init__.py":
            continue
        rel = path.relative_to(PACKAGE).as_posix()
        if not any(rel == n or rel.endswith("/" + n) or n.endswith(rel) for n in named):
            missing.append(rel)
    assert not missing, f"docs/architecture.md does not name: {missing}"
