"""Builds the C++ extension torch_svdjac._C (metadata lives in pyproject.toml)."""
import glob
import os

from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

debug = os.environ.get("SVDJAC_DEBUG", "0") == "1"
sanitize = os.environ.get("SVDJAC_SANITIZE", "")  # e.g. "address,undefined"

# Sanitizer builds (scripts/sanitize.sh) use -O1: readable stack traces at usable speed.
cxx_flags = ["-O0", "-g"] if debug else ["-O1"] if sanitize else ["-O3"]
link_flags = []
if sanitize:
    cxx_flags += [f"-fsanitize={sanitize}", "-fno-omit-frame-pointer", "-g"]
    link_flags += [f"-fsanitize={sanitize}"]

setup(
    ext_modules=[
        CppExtension(
            "torch_svdjac._C",
            sorted(glob.glob("csrc/*.cpp")),
            extra_compile_args={"cxx": cxx_flags + ["-fopenmp"]},
            extra_link_args=link_flags + ["-fopenmp"],
        )
    ],
    cmdclass={"build_ext": BuildExtension},
)
