"""Finding a shared libLLVM that Dr.Jit 1.5 accepts, for Mitsuba's ``llvm_*`` variants.

Dr.Jit refuses LLVM 14 and LLVM 15 crashes on AVX-512 ("Cannot select ... fminimum");
Debian's libllvm19 works. ``python mitsuba_plugin/llvm.py --ensure`` (run as a script, so nothing imports Dr.Jit first) installs it with
apt-get when no good one is present (as root), or stops with a message saying what to
install. Importing :mod:`mitsuba_plugin` sets ``DRJIT_LIBLLVM_PATH`` from
:func:`find_libllvm` when the user has not set it.
"""
from __future__ import annotations

import glob
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

#: LLVM major versions in order of preference (19 is the one we test with).
GOOD_MAJORS = (19, 18, 17, 16, 20, 21, 22)
BAD_MAJORS = {14: "refused by Dr.Jit 1.5", 15: "crashes on AVX-512 CPUs"}
APT_PACKAGE = "libllvm19"

_DIRS = ["/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
         "/usr/local/lib", "/usr/lib/llvm-*/lib", "/opt/homebrew/opt/llvm/lib",
         "/usr/local/opt/llvm/lib"]
_NAME = re.compile(r"libLLVM(?:-(\d+)(?:\.\d+)*\.(?:so|dylib)|\.so\.(\d+))")


def candidates() -> dict[int, Path]:
    """Shared libLLVMs on this machine, by major version."""
    found: dict[int, Path] = {}
    for pattern in _DIRS:
        for d in sorted(glob.glob(pattern)):
            for f in sorted(glob.glob(os.path.join(d, "libLLVM*"))):
                m = _NAME.search(os.path.basename(f))
                if m:
                    found.setdefault(int(m.group(1) or m.group(2)), Path(f))
    return found


def find_libllvm() -> Path | None:
    """The preferred good libLLVM, or None."""
    found = candidates()
    for major in GOOD_MAJORS:
        if major in found:
            return found[major]
    return None


def configure() -> Path | None:
    """Point Dr.Jit at a good libLLVM unless the user already chose one."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return Path(os.environ["DRJIT_LIBLLVM_PATH"])
    lib = find_libllvm()
    if lib is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = str(lib)
    return lib


def _advice() -> str:
    found = candidates()
    bad = ", ".join(f"LLVM {m} ({BAD_MAJORS[m]})" for m in sorted(found) if m in BAD_MAJORS)
    return ("No shared libLLVM that Dr.Jit 1.5 accepts was found"
            + (f" (only {bad})" if bad else "") + ". Install one, for example "
            f"'apt-get install {APT_PACKAGE}' on Debian or Ubuntu, or set DRJIT_LIBLLVM_PATH "
            "to a libLLVM of version 16 or later (not 15).")


def ensure(install: bool = True) -> Path:
    """Return a good libLLVM, installing Debian's libllvm19 with apt-get if allowed."""
    lib = find_libllvm()
    if lib is None and install and shutil.which("apt-get") and os.geteuid() == 0:
        print(f"installing {APT_PACKAGE} with apt-get (Dr.Jit needs a shared libLLVM)",
              file=sys.stderr)
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        if subprocess.run(["apt-get", "install", "-y", "-q", APT_PACKAGE], env=env).returncode:
            subprocess.run(["apt-get", "update", "-q"], env=env, check=False)
            subprocess.run(["apt-get", "install", "-y", "-q", APT_PACKAGE], env=env, check=False)
        lib = find_libllvm()
    if lib is None:
        raise SystemExit(_advice())
    return lib


if __name__ == "__main__":
    print(ensure(install="--ensure" in sys.argv))
