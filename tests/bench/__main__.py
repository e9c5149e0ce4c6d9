"""`make bench`: run every benchmark module tests/bench/bench_*.py (its `main()`), in order.

Benchmarks print their figures and the ratio against a baseline measured in the same run;
they are not part of the test suite because shared machines make timings noisy.
`python -m tests.bench NAME ...` runs only the named ones (e.g. `reader`).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if argv:
        names = [n for n in names if n.removeprefix("bench_") in argv or n in argv]
    for name in names:
        print(f"== {name.removeprefix('bench_')} ==", flush=True)
        importlib.import_module(f"tests.bench.{name}").main()
        print(flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
