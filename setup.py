"""Build the compiled kernels of ``offboard.native`` (C, CPython API).

Every ``offboard/native/*.c`` is one extension module ``offboard.native._<name>``. Each has a
pure-Python reference in the package it serves, and the tests hold the two to the same numbers (bit
for bit where the operation order is the same: ``-ffp-contract=off`` keeps the compiler from fusing
a multiply and an add into one rounding, which would differ from CPython's float arithmetic).

A machine without a C compiler still installs: the build of a kernel that fails is reported and
skipped, and ``offboard.native.load`` returns None for it, so the pure-Python path flies
(``tests/test_native.py`` fails there, so CI does not pass silently without the kernels).
"""

from __future__ import annotations

import glob
import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

CFLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c11", "-Wall", "-Wno-unused-function"]


class OptionalBuildExt(build_ext):
    """build_ext that reports a kernel it cannot compile instead of failing the install."""

    def build_extension(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back to pure Python
            print(f"warning: {ext.name} not built ({exc}); the pure-Python path will be used", file=sys.stderr)


here = os.path.dirname(os.path.abspath(__file__))
sources = sorted(glob.glob(os.path.join("offboard", "native", "*.c"), root_dir=here))
ext_modules = [
    Extension(
        "offboard.native._" + os.path.splitext(os.path.basename(src))[0],
        [src],
        extra_compile_args=[] if sys.platform == "win32" else CFLAGS,
    )
    for src in sources
]

setup(ext_modules=ext_modules, cmdclass={"build_ext": OptionalBuildExt})
