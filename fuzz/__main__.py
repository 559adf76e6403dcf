"""Coverage-guided fuzzing of runwaynav's entry points with atheris (libFuzzer for Python).

    python -m fuzz --list                              the targets
    python -m fuzz <target> -runs=100000               run a target (any libFuzzer option)
    python -m fuzz <target> -max_total_time=180 DIR    ... for 3 minutes, growing corpus DIR
    python -m fuzz table                               the corpus table of docs/reliability.md

Targets (``fuzz.targets.TARGETS``): ``mcap``, ``tlog``, ``dataflash`` (``open_log`` on a file of
that type), ``config`` (the TOML loaders), ``filter`` (``NavigationFilter.push`` on a damaged
simulated approach), ``image`` (``vision.image`` and ``MarkerDetector.detect`` on decoded
PNG/JPEG bytes, raw arrays and painted frames) and ``link`` (datagrams into
``MavlinkLink.receive_datagram``, no socket). Without a corpus directory the target's seeds are written to a temporary
one. Crashing inputs are written to ``fuzz-findings/<target>-crash-<sha1>`` (libFuzzer's
``-artifact_prefix``); replay one with ``python -m fuzz <target> fuzz-findings/<file>``.

Needs the optional extra ``fuzz`` (``pip install atheris``); nothing else in runwaynav does.
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

#: packages whose code atheris instruments for coverage
INSTRUMENTED = ["datasets", "vision", "fusion", "faults", "fuzz", "pymavlink", "mcap", "tomllib",
                "pydantic"]
#: ... except the modules of numba kernels: numba compiles a function from its bytecode, and
#: cannot type the coverage calls atheris puts into it (every call of a kernel then raised
#: numba's TypingError; ``tests/robustness/test_fuzz_harness.py`` keeps this list complete)
NOT_INSTRUMENTED = ["vision.kernels", "fusion.ekf"]
#: targets instrumented for coverage only, without atheris' comparison (dataflow) tracing, which
#: keeps the result of every traced comparison of numpy arrays alive (atheris 2.3: 200 calls of
#: ``return a > 0`` on a 1 MB array grow RSS by 200 MB): the detector under ``image`` grew by
#: ~2.4 MB per input and reached the 4 GB RSS limit after ~1,100 inputs
NO_DATAFLOW = {"image"}


def instrumentation(target: str):
    """The context manager that instruments the imports for ``target``."""
    import atheris

    if target in NO_DATAFLOW:  # instrument_imports always traces dataflow
        from atheris.import_hook import HookManager

        return HookManager({p.split(".")[0] for p in INSTRUMENTED}, set(NOT_INSTRUMENTED), True,
                           trace_dataflow=False)
    return atheris.instrument_imports(include=INSTRUMENTED, exclude=NOT_INSTRUMENTED)


def _usage() -> str:
    from fuzz.targets import TARGETS

    lines = [__doc__.strip(), "", "targets:"]
    lines += [f"  {t.name:<10} {t.description}" for t in TARGETS.values()]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "--list"):
        print(_usage())
        return 0
    if argv[0] == "table":
        from fuzz.corpus import main as table

        return table(argv[1:])
    name, options = argv[0], argv[1:]
    try:
        import atheris
    except ImportError:
        print("python -m fuzz needs atheris: pip install atheris (the 'fuzz' extra)",
              file=sys.stderr)
        return 2
    with instrumentation(name):
        from fuzz import targets
        import datasets.logs  # noqa: F401 - imported here to be instrumented
        import datasets.config  # noqa: F401
        import fusion.filter  # noqa: F401
        import faults.scenario  # noqa: F401
        import vision.detector  # noqa: F401
        import datasets.mavlink_link  # noqa: F401
    target = targets.TARGETS.get(name)
    if target is None:
        print(f"unknown target {name!r}; known: {', '.join(targets.TARGETS)}", file=sys.stderr)
        return 2
    if name == "filter":
        targets.approach()  # simulate once before fuzzing starts
    if not any(not o.startswith("-") for o in options):  # no corpus directory: the seeds
        corpus = Path(tempfile.mkdtemp(prefix=f"runwaynav-{name}-corpus-"))
        for k, seed in enumerate(target.seeds()):
            (corpus / f"seed{k}").write_bytes(seed)
        options.append(str(corpus))
    if not any(o.startswith("-artifact_prefix=") for o in options):
        findings = Path("fuzz-findings")
        findings.mkdir(exist_ok=True)
        options.insert(0, f"-artifact_prefix={findings}/{name}-")
    atheris.Setup([f"fuzz-{name}", *options], target.one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
