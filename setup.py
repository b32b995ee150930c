"""Builds the optional compiled kernel (daemon/khe/_kernel.c, on the system's GMP).

Everything else is declared in pyproject.toml.  Where the kernel cannot be built (no C compiler,
no GMP headers: `apt install gcc libgmp-dev python3-dev`), the install still succeeds with a
warning and the pure gmpy2 path runs; `khe-stage bench` and the daemon's start-up line say which
kernel is in use.  Set KHE_STAGE_REQUIRE_KERNEL=1 to make a failed build an error instead.
"""
import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class OptionalBuildExt(build_ext):
    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - any compiler or platform failure: fall back
            self._fallback(exc)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001
            self._fallback(exc)

    @staticmethod
    def _fallback(exc):
        if os.environ.get("KHE_STAGE_REQUIRE_KERNEL") == "1":
            raise exc
        print(f"khe-stage: the compiled KHE kernel was not built ({exc}); the pure gmpy2 path will run. "
              "It needs a C compiler, Python's headers and GMP's headers (Debian: gcc python3-dev libgmp-dev).",
              file=sys.stderr)


setup(
    ext_modules=[Extension("khe_stage.daemon.khe._kernel", ["daemon/khe/_kernel.c"], libraries=["gmp"],
                           extra_compile_args=["-O2"])],
    cmdclass={"build_ext": OptionalBuildExt},
)
