"""Run every benchmarks/bench_*.py in turn and print its report (`make bench`)."""

import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent


def main() -> int:
    failures = []
    for script in sorted(HERE.glob("bench_*.py")):
        print(f"\n=== {script.name} ===", flush=True)
        module = f"benchmarks.{script.stem}"  # run as modules from the repository root: they import tests.support
        if subprocess.run([sys.executable, "-m", module], cwd=HERE.parent).returncode != 0:
            failures.append(script.name)
    if failures:
        print(f"\nfailed: {', '.join(failures)}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
