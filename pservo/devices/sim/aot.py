"""Ahead-of-time build of the simulated rig's kernel (start-up, issue 12).

Loading numba and its compiled cache costs about a second per process, most of
``pservo check`` and of a short sim track. ``python -m pservo.devices.sim.aot``
(run by ``make install``) compiles :func:`pservo.devices.sim.kernel_jit.advance`
with numba's ahead-of-time compiler (``numba.pycc``, needs a C compiler) into
an extension module ``_kernel_aot*.so`` beside this file, and writes its stamp
``_kernel_aot.stamp``: the SHA-256 of the kernel's source files and numba's and
Python's versions. :func:`load` imports the module only if the stamp matches
the sources as they are now; otherwise (never built, an edited kernel, another
numba) the caller uses the numba version. Same functions, same LLVM, no
fast-math: the two give the same numbers (tests/test_sim_kernel.py).

The build takes 10-30 s; a failed build changes nothing (numba is used).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODULE = "_kernel_aot"
STAMP = HERE / f"{MODULE}.stamp"
SOURCES = ("kernel.py", "kernel_jit.py", "aot.py")
SIGNATURE = "UniTuple(f8, 4)(f8[::1], f8[::1], f8, i8, f8)"


def stamp(numba_version: str | None = None) -> str:
    """What a build is of: the kernel's sources and the versions that compiled it."""
    if numba_version is None:
        from importlib.metadata import version

        numba_version = version("numba")
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((HERE / name).read_bytes())
    h.update(f"numba {numba_version} python {sys.version_info[:2]} {sys.platform}".encode())
    return h.hexdigest()


def _built_path() -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = HERE / (MODULE + suffix)
        if path.exists():
            return path
    return None


def load():
    """The ahead-of-time ``advance``, or None if it is not built for these sources."""
    path = _built_path()
    if path is None:
        return None
    try:
        if STAMP.read_text().strip() != stamp():
            return None
        spec = importlib.util.spec_from_file_location(f"pservo.devices.sim.{MODULE}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.advance
    except (OSError, ImportError, AttributeError):
        return None


def build() -> Path:
    """Compile the kernel ahead of time beside this file; returns the module's path."""
    from numba.pycc import CC

    from pservo.devices.sim import kernel_jit

    STAMP.unlink(missing_ok=True)
    cc = CC(MODULE)
    cc.output_dir = str(HERE)
    cc.verbose = False
    cc.export("advance", SIGNATURE)(kernel_jit.advance.py_func)
    cc.compile()
    STAMP.write_text(stamp() + "\n")
    path = _built_path()
    if path is None:
        raise RuntimeError("numba.pycc wrote no module")
    return path


def main() -> None:
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numba.pycc's own deprecation notice
            path = build()
    except Exception as exc:  # noqa: BLE001 (any failure: numba's kernel stays in use)
        print(f"pservo: note: the sim kernel was not compiled ahead of time ({type(exc).__name__}: {exc}); "
              "numba compiles it on the first sim run instead", file=sys.stderr)
        return
    if load() is None:
        print("pservo: note: the ahead-of-time sim kernel does not load; numba is used", file=sys.stderr)
        return
    print(f"sim kernel compiled ahead of time: {path}")


if __name__ == "__main__":
    main()
