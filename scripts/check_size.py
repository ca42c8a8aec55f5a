"""The application layer's size limits (issue 35): no function over 80 lines, no signature over 10 parameters.

Counts every ``def`` under ``powerbeam/`` by its source lines (decorators excluded) and its parameters (``self``
and ``cls`` excluded; ``*args`` and ``**kwargs`` count one each). Prints each offender and exits 1 if any;
tests/test_docs.py runs it, so CI does.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MAX_LINES = 80
MAX_PARAMETERS = 10


def offenders(root: Path) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            a = node.args
            names = [p.arg for p in a.posonlyargs + a.args + a.kwonlyargs]
            count = len(names) - (names[:1] in (["self"], ["cls"])) + (a.vararg is not None) + (a.kwarg is not None)
            lines = node.end_lineno - node.lineno + 1
            where = f"{path}:{node.lineno} {node.name}"
            if lines > MAX_LINES:
                out.append(f"{where}: {lines} lines (at most {MAX_LINES})")
            if count > MAX_PARAMETERS:
                out.append(f"{where}: {count} parameters (at most {MAX_PARAMETERS})")
    return out


def main() -> int:
    found = offenders(Path(sys.argv[1] if len(sys.argv) > 1 else "powerbeam"))
    print("\n".join(found) or "powerbeam/: every function within the limits")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
