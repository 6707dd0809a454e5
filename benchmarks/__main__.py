"""``python -m benchmarks [NAME ...] [--quick]``: run the benchmarks (printed tables).

Each module in this folder with a ``main(argv)`` is a benchmark; NAME selects some (prefix match,
e.g. ``scenedb``). ``--quick`` is passed to the benchmarks that accept it.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import pkgutil
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parent
    names = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if not m.name.startswith("_"))
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    p.add_argument("select", nargs="*", help=f"benchmarks to run (prefixes of: {', '.join(names)})")
    p.add_argument("--quick", action="store_true", help="small sizes where a benchmark supports it")
    args = p.parse_args(argv)
    chosen = [n for n in names if not args.select or any(n.startswith(s) for s in args.select)]
    if not chosen:
        p.error(f"no benchmark matches {args.select}")
    status = 0
    for name in chosen:
        mod = importlib.import_module(f"benchmarks.{name}")
        if not hasattr(mod, "main"):
            continue
        src = inspect.getsource(mod)
        sub_argv = ["--quick"] if args.quick and "--quick" in src else []
        print(f"\n=== benchmarks.{name} {' '.join(sub_argv)}", flush=True)
        t0 = time.perf_counter()
        rc = int(mod.main(sub_argv) or 0)
        print(f"=== benchmarks.{name}: exit {rc} in {time.perf_counter() - t0:.1f} s", flush=True)
        status = status or rc
    return status


if __name__ == "__main__":
    sys.exit(main())
