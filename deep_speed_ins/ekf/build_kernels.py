"""``python -m deep_speed_ins.ekf.build_kernels``: compile the filter's kernels ahead of time.

Writes the extension module :data:`~deep_speed_ins.ekf.compiled.AOT_MODULE` beside the kernel sources
(numba's ``pycc``, for the CPU family, not this CPU's extensions, so the build runs wherever the
package is installed), with the entry points and signatures of
:data:`~deep_speed_ins.ekf.compiled.ENTRY_POINTS` and the digest of the sources
(:func:`~deep_speed_ins.ekf.compiled.source_digest`), which :mod:`deep_speed_ins.ekf.compiled` checks
before it uses the build. Needs numba and a C compiler (``cc``); ``make`` runs it after installing,
with ``--if-stale``: nothing is compiled while the build in place was made from the current
sources. Exits 0 after writing the module (or finding it up to date), 1 with one line on stderr when
it cannot (the kernels then run JIT-compiled, as before); a missing compiler is found before anything
is compiled.
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import shutil
import sys
import sysconfig
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

__all__ = ["build", "main", "missing_compiler", "up_to_date"]

_DIGEST = 0  # set by build() before compiling: numba freezes the global into kernels_digest


def kernels_digest() -> int:
    """The source digest the build was made from (exported as ``kernels_digest``)."""
    return _DIGEST


def build(out_dir: Path | None = None) -> Path:
    """Compile :data:`~deep_speed_ins.ekf.compiled.ENTRY_POINTS` into the extension module in
    ``out_dir`` (default: the package directory); returns its path."""
    global _DIGEST  # noqa: PLW0603  (the constant numba compiles into kernels_digest)
    from deep_speed_ins.ekf import compiled  # noqa: PLC0415

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending-deprecation notice
        pycc: Any = importlib.import_module("numba.pycc")  # numba is not annotated

    target = Path(out_dir) if out_dir is not None else Path(__file__).resolve().parent
    name = compiled.AOT_MODULE.rsplit(".", 1)[1]
    _DIGEST = compiled.source_digest()
    cc = pycc.CC(name)
    cc.verbose = False
    for entry, (module, signature) in compiled.ENTRY_POINTS.items():
        dispatcher = getattr(importlib.import_module(f"deep_speed_ins.ekf.{module}"), entry)
        cc.export(entry, signature)(dispatcher.py_func)
    cc.export("kernels_digest", "i8()")(kernels_digest)
    with tempfile.TemporaryDirectory(prefix="deep_speed_ins_kernels_") as tmp:
        cc.output_dir = tmp
        cc.compile()  # a failed compile leaves the previous build in place
        built = next(Path(tmp).glob(f"{name}.*"))
        for old in target.glob(f"{name}.*"):
            old.unlink()
        final = target / built.name
        shutil.move(built, final)  # the temporary directory may be on another file system
    return final


def up_to_date() -> bool:
    """Whether the package holds a build made from the current kernel sources (whatever
    ``DEEP_SPEED_INS_KERNELS`` says)."""
    from deep_speed_ins.ekf import compiled  # noqa: PLC0415

    return compiled.current_build()[0] is not None


def missing_compiler() -> str | None:
    """The C compiler Python's build configuration names (``CC``, ``cc`` when unset) when it is not on
    ``PATH``, else None (pycc compiles with it)."""
    cc = shlex.split(str(sysconfig.get_config_var("CC") or "cc")) or ["cc"]
    return None if shutil.which(cc[0]) else cc[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deep_speed_ins.ekf.build_kernels", description=__doc__.split("\n", 1)[0]
    )
    parser.add_argument("--out-dir", type=Path, default=None, help="where to write (default: the package)")
    parser.add_argument(
        "--if-stale",
        action="store_true",
        help="compile only when the package's build is missing or was made from other sources",
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.if_stale and args.out_dir is None and up_to_date():
        print("build_kernels: the ahead-of-time build is up to date", file=sys.stderr)
        return 0
    cc = missing_compiler()
    if cc is not None:
        print(
            f"build_kernels: cannot compile the filter's kernels ahead of time (no C compiler: {cc!r} "
            "is not on PATH); they stay JIT-compiled",
            file=sys.stderr,
        )
        return 1
    try:
        path = build(args.out_dir)
    except Exception as err:  # a missing compiler or numba: say so in one line, keep the JIT kernels
        print(
            f"build_kernels: cannot compile the filter's kernels ahead of time "
            f"({type(err).__name__}: {' '.join(str(err).split())[:300]}); they stay JIT-compiled",
            file=sys.stderr,
        )
        return 1
    print(f"build_kernels: wrote {path} in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
