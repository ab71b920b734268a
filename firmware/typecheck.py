"""Type-check the firmware against MicroPython's stubs (run on a PC: ``python firmware/typecheck.py``).

mypy refuses site-packages on its search path, and the rp2 port's stubs
(``micropython-rp2-rpi-pico-stubs``) install their modules (``machine``,
``rp2``, ``time``, ...) at the top of site-packages; so their files are
linked into a temporary folder that becomes the search path, and
``micropython-stdlib-stubs`` replaces CPython's standard library as the
typeshed.  The settings are ``firmware/mypy.ini``'s.  Exit status: mypy's.
"""

import os
import subprocess
import sys
import sysconfig
import tempfile
from importlib import metadata
from pathlib import Path

STUBS = ("micropython-rp2-rpi_pico-stubs", "micropython-stdlib-stubs")


def main():
    root = Path(__file__).resolve().parents[1]
    purelib = Path(sysconfig.get_paths()["purelib"])
    tops: set[str] = set()
    for dist in STUBS:
        try:
            files = metadata.files(dist) or []
        except metadata.PackageNotFoundError:
            print(f"typecheck: {dist} is not installed (pip install -e '.[firmware]')", file=sys.stderr)
            return 2
        tops |= {Path(str(f)).parts[0] for f in files}
    tops = {t for t in tops if t.endswith(".pyi") or (purelib / t / "__init__.pyi").exists()}
    tops.discard("stdlib")
    with tempfile.TemporaryDirectory(prefix="armcal-mpstubs-") as tmp:
        for top in sorted(tops):
            os.symlink(purelib / top, Path(tmp) / top)
        env = dict(os.environ, MYPYPATH=os.pathsep.join([str(root / "firmware"), tmp]))
        cmd = [sys.executable, "-m", "mypy", "--config-file", str(root / "firmware" / "mypy.ini"),
               "--custom-typeshed-dir", str(purelib)]
        return subprocess.call(cmd, cwd=root, env=env)


if __name__ == "__main__":
    sys.exit(main())
