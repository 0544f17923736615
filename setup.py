"""The fast ICP kernel, compiled when the package is built or installed.

Everything else about the package is in pyproject.toml. The kernel is a plain C ABI library that
neucov loads with ctypes (neucov/icp/_native/build.py), so it is built as an extension without a
Python module init. It is optional: without a C++ compiler at install time the package installs
anyway and the kernel is compiled at first use, or the engine falls back to torch (and says so).
A file beside the library records the hash of the source it was built from, so an edited kernel
in a checkout is never served by a stale build.
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCE = "neucov/icp/_native/fast_icp.cpp"
# The same flags as the first-use build: no FMA contraction, no fast-math (Open3D's rounding).
FLAGS = ["-O3", "-std=c++17", "-fopenmp", "-ffp-contract=off"]


class OptionalKernel(build_ext):
    def get_export_symbols(self, ext):
        return []  # a ctypes library, not a Python module: no PyInit_ symbol

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # no compiler or no OpenMP: first-use build or torch later
            print(f"neucov: the fast ICP kernel was not built at install time ({exc})")
            return
        built = Path(self.get_ext_fullpath(ext.name))
        digest = hashlib.sha256(Path(SOURCE).read_bytes()).hexdigest()
        built.with_name(built.name.split(".")[0] + ".sha256").write_text(digest + "\n")


setup(
    ext_modules=[
        Extension(
            "neucov.icp._native._fast_icp",
            [SOURCE],
            language="c++",
            extra_compile_args=FLAGS,
            extra_link_args=["-fopenmp"],
            optional=True,
        )
    ],
    cmdclass={"build_ext": OptionalKernel},
)
