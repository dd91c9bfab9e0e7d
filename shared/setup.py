"""Builds the optional compiled codec; everything else is in pyproject.toml.

``optional=True``: without a C compiler (a slim container image) the package installs without
it and :mod:`afrg_shared.codec` runs its generated Python codec instead.
"""

import numpy
from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "afrg_shared._ccodec", ["afrg_shared/_ccodec.c"], include_dirs=[numpy.get_include()], optional=True,
    extra_compile_args=["-O3", "-std=c11", "-Wall", "-Wextra", "-Wno-unused-parameter",
                        "-Wno-missing-field-initializers"])])
