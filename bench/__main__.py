"""Run every bench module in this package and print one ``name: value`` line per figure."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import traceback

import bench


def main(argv: list[str] | None = None) -> int:
    names = sys.argv[1:] if argv is None else argv
    failed = 0
    for info in sorted(pkgutil.iter_modules(bench.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or (names and info.name not in names):
            continue
        module = importlib.import_module(f"bench.{info.name}")
        run = getattr(module, "run", None)
        if run is None:
            continue
        try:
            for name, value in run():
                text = f"{value:.6g}" if isinstance(value, float) else str(value)
                print(f"{info.name}.{name}: {text}", flush=True)
        except Exception:
            failed += 1
            print(f"{info.name}: FAILED", flush=True)
            traceback.print_exc()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
