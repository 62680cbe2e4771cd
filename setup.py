"""The one compiled part of bpmjax: the native beam-load kernel (bpmjax/native/beam_loads.cc).

Everything else is in pyproject.toml.  The kernel is an optional extension: where it does not build
(no C++ compiler, no XLA FFI headers) the install goes on without it and ``beams.loads`` uses the
pure-JAX closed form (``bpmjax.native.available()`` says which).  The XLA FFI headers come from the
jax/jaxlib of the build environment (pyproject.toml's [build-system] requires jax).  The library is
loaded with ctypes; its Python module init is empty (only so that tools importing every module of the package
can import it) and it links against no Python library.
"""
import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# -O3 without -march=native (the library may run on another machine than the one that built it;
# the kernel carries an AVX2 build of its own chosen at run time); -ffp-contract=off: no FMA
# contraction (a*b + c rounded twice, as XLA:CPU evaluates the closed form); -fno-math-errno and
# -fno-trapping-math let the compiler vectorise sqrt and the selects of the straight-line kernel
# (neither changes a result).
FLAGS = ["-std=c++17", "-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]


class OptionalBuildExt(build_ext):
    """build_ext that finds the FFI headers from jax when it runs, and skips the kernel on failure."""

    def build_extensions(self):
        if os.environ.get("BPMJAX_NATIVE_BUILD", "1") == "0":
            print("bpmjax: BPMJAX_NATIVE_BUILD=0, the native beam kernel is not built (pure JAX)")
            self.extensions = []
            return
        try:
            import jax.ffi

            include = jax.ffi.include_dir()
        except Exception as err:  # any failure: build without the kernel
            print(f"bpmjax: no XLA FFI headers ({err}); the native beam kernel is not built (pure JAX)")
            self.extensions = []
            return
        for ext in self.extensions:
            ext.include_dirs.append(include)
        super().build_extensions()

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as err:  # a compiler error, or no compiler
            print(f"bpmjax: building {ext.name} failed ({err}); the pure-JAX beam loads are used instead")


setup(
    ext_modules=[Extension("bpmjax.native._beam_loads", ["bpmjax/native/beam_loads.cc"], language="c++",
                           depends=["bpmjax/native/beam_kernel.h"], extra_compile_args=FLAGS, optional=True)],
    cmdclass={"build_ext": OptionalBuildExt},
)
