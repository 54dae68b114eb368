"""Vendor three.js into ``static/vendor/`` from the npm registry (run by hand when upgrading; the files are
committed, so nothing is fetched when the server runs or is installed):

    uv run python -m fabscan.serve.vendor [VERSION]

Takes ``npm pack three@VERSION``'s minified module build (``three.module.min.js`` and the ``three.core.min.js``
it imports), the orbit controls and the licence, and writes ``static/vendor/MANIFEST.json`` with their SHA-256
sums (the tests check the files against it).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

VERSION = "0.180.0"
VENDOR = Path(__file__).resolve().parent / "static" / "vendor"
FILES = {"build/three.module.min.js": "three.module.min.js", "build/three.core.min.js": "three.core.min.js",
         "examples/jsm/controls/OrbitControls.js": "OrbitControls.js", "LICENSE": "LICENSE"}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def vendor(version: str = VERSION) -> dict:
    """Fetch three@``version`` with npm and write the vendored files and their manifest; the manifest."""
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["npm", "pack", f"three@{version}", "--silent"], cwd=tmp, check=True, capture_output=True)
        tgz = next(Path(tmp).glob("three-*.tgz"))
        with tarfile.open(tgz) as tar:
            tar.extractall(tmp, filter="data")
        VENDOR.mkdir(parents=True, exist_ok=True)
        for src, dst in FILES.items():
            shutil.copyfile(Path(tmp) / "package" / src, VENDOR / dst)
    manifest = {"package": "three", "version": version, "source": f"npm pack three@{version}",
                "files": {dst: sha256(VENDOR / dst) for dst in FILES.values()}}
    (VENDOR / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


if __name__ == "__main__":
    print(json.dumps(vendor(*sys.argv[1:2]), indent=2))
