"""Cost of verifying a bank and a split where training and evaluation open them.

Opens each folder three ways: sizes only (`--no-verify`), sha256 with an empty verdict
cache (the first open), and sha256 with the verdicts cached (every later open of unchanged
files). Prints one row per folder; asserts nothing. The cache lives in a temporary folder,
so the user's cache is left alone.

Run: python bench/verify.py --bank data/demo/bank --split data/demo/splits/train
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _row(name, folder, open_, cheap, full, cache, repeats) -> None:
    size = sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
    sizes = _best(lambda: open_(cheap), repeats)

    def first():
        for entry in cache.glob("verified/*.json"):
            entry.unlink()
        open_(full)

    cold = _best(first, repeats)
    open_(full)
    cached = _best(lambda: open_(full), repeats)
    print(
        f"{name:<6} {size / 1e6:>7.1f} {sizes * 1e3:>9.1f}ms {cold * 1e3:>11.1f}ms "
        f"{cached * 1e3:>12.1f}ms {size / 1e6 / cold:>11.0f}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bank", required=True, help="bank folder (python -m scenes build-bank)")
    parser.add_argument("--split", required=True, help="split folder (python -m scenes generate)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        os.environ["PRIOREYE_CACHE"] = cache
        from memory_bank import MemoryBank
        from scenes.split import open_split

        opens = {
            "bank": (args.bank, lambda v: MemoryBank.load(args.bank, verify=v), "size", "full"),
            "split": (args.split, lambda v: open_split(args.split, verify=v), "size", "full"),
        }
        print(f"load average {os.getloadavg()[0]:.2f}, best of {args.repeats}")
        print(
            f"{'folder':<6} {'MB':>7} {'sizes only':>11} {'sha256 first':>13} "
            f"{'sha256 cached':>14} {'first MB/s':>11}"
        )
        for name, (folder, open_, cheap, full) in opens.items():
            _row(name, pathlib.Path(folder), open_, cheap, full, pathlib.Path(cache), args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
