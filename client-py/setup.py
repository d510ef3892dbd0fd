"""Generates the gRPC stubs from ../proto at build/install time (never hand-edited, never stale).

The stubs go to src/policystop/v1/ (git-ignored), with PROTO_SHA256, the digest of the .proto files
they came from; a test compares it with a fresh digest of proto/ so stale stubs cannot pass.
"""

import hashlib
import os
from pathlib import Path

from setuptools import setup

HERE = Path(__file__).resolve().parent
PROTO_ROOT = Path(os.environ.get("POLICYSTOP_PROTO_DIR", HERE.parent / "proto")).resolve()
OUT = HERE / "src" / "policystop"


def proto_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.proto")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def generate_stubs() -> None:
    from grpc_tools import protoc

    protos = sorted(str(p) for p in PROTO_ROOT.rglob("*.proto"))
    if not protos:
        raise SystemExit(f"no .proto files under {PROTO_ROOT}")
    args = ["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"--python_out={OUT.parent}",
            f"--pyi_out={OUT.parent}", f"--grpc_python_out={OUT.parent}", *protos]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    # policystop/v1 becomes a package; its digest records which .proto files it came from.
    stub_dir = OUT / "v1"
    (stub_dir / "__init__.py").write_text("")
    (stub_dir / "PROTO_SHA256").write_text(proto_digest(PROTO_ROOT) + "\n")


# Generated before setup() so that package discovery finds policystop.v1 in wheels and editable
# installs alike. An unpacked sdist has no ../proto but already carries the stubs.
if PROTO_ROOT.is_dir():
    generate_stubs()

setup(package_data={"policystop.v1": ["PROTO_SHA256"]})
