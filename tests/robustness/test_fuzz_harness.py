"""The fuzz harness (``python -m fuzz``): every module with numba kernels is kept out of
atheris' instrumentation, whose coverage calls numba cannot compile (the ``image`` target's
every input raised numba's TypingError out of ``vision.kernels`` before this list existed), and
the ``image`` target is instrumented without atheris' leaking comparison tracing."""
import ast
from pathlib import Path

import pytest

from fuzz.__main__ import INSTRUMENTED, NOT_INSTRUMENTED

ROOT = Path(__file__).resolve().parents[2]


def _numba_modules() -> set[str]:
    out = set()
    for pkg in INSTRUMENTED:
        folder = ROOT / pkg
        if not folder.is_dir():
            continue  # a third-party package
        for path in folder.rglob("*.py"):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n == "numba" or n.startswith("numba.") for n in names):
                    rel = path.relative_to(ROOT).with_suffix("")
                    out.add(".".join(p for p in rel.parts if p != "__init__"))
    return out


def test_every_module_with_numba_kernels_is_not_instrumented():
    found = _numba_modules()
    assert "vision.kernels" in found  # the scan sees the kernels we know of
    assert found <= set(NOT_INSTRUMENTED), sorted(found - set(NOT_INSTRUMENTED))


def test_the_image_target_is_instrumented_without_the_leaking_comparison_tracing(tmp_path,
                                                                                monkeypatch):
    """atheris' dataflow tracing keeps traced comparisons' numpy results alive; the harness
    instruments the ``image`` target without it, other targets with it."""
    pytest.importorskip("atheris")  # the 'fuzz' extra
    import sys

    import numpy as np

    from fuzz.__main__ import instrumentation

    (tmp_path / "fuzzcmp_probe.py").write_text("def f(a):\n    return a > 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr("fuzz.__main__.INSTRUMENTED", ["fuzzcmp_probe"])

    def growth_mb(target: str) -> float:
        sys.modules.pop("fuzzcmp_probe", None)
        with instrumentation(target):
            import fuzzcmp_probe
        a = np.ones(1_000_000)  # 1 MB results
        fuzzcmp_probe.f(a)
        before = _rss_mb()
        for _ in range(100):
            fuzzcmp_probe.f(a)
        return _rss_mb() - before

    assert growth_mb("image") < 20.0
    assert growth_mb("dataflash") > 60.0  # the leak this avoids (if atheris fixes it: drop this)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6
