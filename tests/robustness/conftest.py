"""Shared pieces of the bad-input corpus: the shared flight logs and a per-session scratch folder
for the generated files. ``fuzz`` is a top-level folder, not an installed package: pytest finds it
through ``pythonpath = ["."]`` in pyproject.toml."""
import os

import pytest

from fuzz import builders, targets

#: the real logs are present (CI always has them: there, a missing log is a failure)
HAVE_LOGS = (builders.LOGS / builders.LOG80K).is_file()
needs_logs = pytest.mark.skipif(not HAVE_LOGS and not os.environ.get("CI"),
                                reason="shared flight logs not present")


@pytest.fixture(scope="session", autouse=True)
def scratch(tmp_path_factory):
    """Every generated file of the session goes to one pytest temporary folder."""
    path = tmp_path_factory.mktemp("corpus")
    targets.set_workdir(path)
    return path


def failures_by_class(cases):
    """Run corpus cases; {input class: [failure, ...]} plus the rows (for counts)."""
    from fuzz.corpus import run_cases

    rows = {}
    run_cases(cases, rows)
    return {k: r.failures for k, r in rows.items() if r.failures}, rows
