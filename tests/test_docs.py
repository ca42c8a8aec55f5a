"""docs/api.md is generated from the docstrings (scripts/api_docs.py) and docs/architecture.md's import graph from
the imports (scripts/architecture_graph.py): neither can drift from the code."""

from __future__ import annotations

import importlib.util
import inspect
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _api_docs():
    return _script("api_docs")


def test_docs_architecture_graph_is_what_the_imports_say() -> None:
    """docs/architecture.md's import graph is generated (scripts/architecture_graph.py, grimp) and current."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    graph = _script("architecture_graph")
    assert graph.update(text) == text, "docs/architecture.md's graph is stale: python3 scripts/architecture_graph.py"
    for library in ("plant", "controller", "recorder"):
        assert not [ln for ln in graph.render().splitlines() if ln.strip().startswith(f"{library} -->")
                    and not ln.strip().endswith("protocol")], f"{library} imports a package other than protocol"


def test_docs_api_md_is_what_the_code_says() -> None:
    """What ``scripts/api_docs.py --check`` compares, rendered in this process (the modules are imported already)."""
    text = (ROOT / "docs" / "api.md").read_text()
    assert _api_docs().render() == text, "docs/api.md is stale: run python3 scripts/api_docs.py"


def test_every_listed_callable_has_its_parameter_section() -> None:
    api = _api_docs()
    text = (ROOT / "docs" / "api.md").read_text()
    sections = {block.split("`", 2)[1]: block for block in text.split("\n### ")[1:]}
    for module_name, names in api.SURFACE.items():
        module = importlib.import_module(module_name)
        for name in names:
            obj = getattr(module, name)
            section = sections[f"{module_name}.{name}"]
            if inspect.isfunction(obj) and [p for p in inspect.signature(obj).parameters if p not in ("self",)]:
                assert "**Parameters**" in section, f"{module_name}.{name}"
                for p in inspect.signature(obj).parameters:
                    assert f"| `{p}` |" in section or f"| `*{p}` |" in section or f"| `**{p}` |" in section
            elif isinstance(obj, type) and hasattr(obj, "model_fields"):
                assert "**Fields**" in section, f"{module_name}.{name}"
                assert all(f"| `{f}` |" in section for f in obj.model_fields), f"{module_name}.{name}"


def test_gpu_check_says_no_cuda_device_with_exit_code_2() -> None:
    """scripts/gpu-check on a host without CUDA: one JSON object saying so, exit code 2, nothing run."""
    import json

    import torch

    if torch.cuda.is_available():
        pytest.skip("this host has a CUDA device: scripts/gpu-check runs its checks instead")
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "gpu-check")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2, done.stderr
    report = json.loads(done.stdout)
    assert report["host"]["cuda_available"] is False and "no CUDA device" in report["result"]
    assert "checks" not in report


@pytest.mark.slow
def test_gpu_check_short_fig8_runs_on_the_cpu(tmp_path) -> None:
    """The short paper-preset figure 8 step of scripts/gpu-check, with the CPU standing in for the GPU."""
    import importlib.machinery
    import importlib.util

    loader = importlib.machinery.SourceFileLoader("gpu_check", str(ROOT / "scripts" / "gpu-check"))
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader("gpu_check", loader))
    loader.exec_module(module)
    result = module.short_fig8(12, tmp_path, devices=("cpu", "cpu"))
    assert result["ok"], result
    assert result["exchanges"] == 12 and result["speedup_cuda_vs_cpu"] > 0


def test_the_application_layer_keeps_its_size_limits(tmp_path) -> None:
    """scripts/check_size.py: no function over 80 lines, no signature over 10 parameters in powerbeam/ (issue 35);
    planted below: a wide signature and a long function fail it."""
    import subprocess
    import sys

    script = ROOT / "scripts" / "check_size.py"
    ok = subprocess.run([sys.executable, str(script), str(ROOT / "powerbeam")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout
    (tmp_path / "bad.py").write_text("def wide(a, b, c, d, e, f, g, h, i, j, k):\n    pass\n\n\ndef long():\n"
                                     + "    x = 1\n" * 80)
    bad = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 1 and "wide: 11 parameters" in bad.stdout and "long: 81 lines" in bad.stdout


def test_test_files_are_named_after_what_they_test() -> None:
    """tests/ mirrors the code as mcap's suite does: ``test_<module>[_<feature>].py``, <module> a module or
    package of the four libraries or the application (``test_docs.py``: the documentation)."""
    names = {"docs"}
    for package in ("plant", "controller", "recorder", "protocol", "powerbeam"):
        for path in (ROOT / package).rglob("*.py"):
            names.add(path.stem if path.stem != "__init__" else path.parent.name)
    stray = []
    for path in sorted((ROOT / "tests").glob("test_*.py")):
        parts = path.stem.removeprefix("test_").split("_")
        if not any("_".join(parts[:i]) in names for i in range(1, len(parts) + 1)):
            stray.append(path.name)
    assert not stray, f"test files not named test_<module>[_<feature>].py: {stray}"
