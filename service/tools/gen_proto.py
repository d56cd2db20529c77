"""Generate the gRPC code of the service and of the SDK from the one ``.proto`` (the source of truth).

Usage: ``python -m service.tools.gen_proto`` (write both) or ``python -m service.tools.gen_proto --check``
(exit 1 when committed code differs from what the ``.proto`` generates).

Targets (:data:`TARGETS`): ``service/grpc_api/generated/`` and the SDK's ``clients/slprnet_client/_proto/``.
protoc names modules after the proto's path (``slprnet/v1/pose_estimation_pb2.py``) and the gRPC module
imports ``from slprnet.v1 import pose_estimation_pb2``, which would resolve to this project's own
``slprnet`` package. The files are therefore flattened into each target's folder and that import is
rewritten to the target's package; the descriptor keeps the proto's own name
``slprnet/v1/pose_estimation.proto`` in both, so server reflection and other-language clients see the
canonical path, and the two descriptors are byte-identical (protobuf's default pool accepts both modules in
one process; a second file of that name with different content would be refused).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO / "service" / "proto"
PROTO_FILE = "slprnet/v1/pose_estimation.proto"
MODULE = "pose_estimation"
COMMAND = "python -m service.tools.gen_proto"


@dataclass(frozen=True)
class Target:
    """Where one copy of the generated code lives and how its files start.

    Attributes:
        name: what the messages call it.
        out_dir: the package folder the modules are written into.
        package: its import path (the gRPC module's import of the messages is rewritten to it).
        header: text put before each generated module (empty: protoc's own first lines).
        init_text: the package's ``__init__.py``.
    """

    name: str
    out_dir: Path
    package: str
    header: str
    init_text: str


SERVICE = Target(
    "the service's gRPC code",
    REPO / "service" / "grpc_api" / "generated",
    "service.grpc_api.generated",
    "",
    f'"""Code generated from {PROTO_FILE} by ``{COMMAND}``; do not edit."""\n',
)
# The SDK is linted and type-checked with the project, and generated code is not for either.
SDK = Target(
    "the SDK's gRPC code",
    REPO / "clients" / "slprnet_client" / "_proto",
    "slprnet_client._proto",
    f"# Generated from service/proto/{PROTO_FILE} by {COMMAND}; do not edit.\n"
    "# ruff: noqa\n# mypy: ignore-errors\n# fmt: off\n",
    f'"""gRPC messages and stubs generated from service/proto/{PROTO_FILE}; do not edit.\n\n'
    f'Regenerate with ``{COMMAND}``."""\n',
)
TARGETS = (SERVICE, SDK)


def generate(out_dir: Path, target: Target = SERVICE) -> list[Path]:
    """Run protoc on the ``.proto`` and write ``target``'s flattened, import-fixed modules into ``out_dir``.

    Returns:
        The written files, sorted.

    Raises:
        RuntimeError: protoc failed.
    """
    # Imported here: grpcio-tools is a development dependency, not part of the serving runtime.
    import grpc_tools
    from grpc_tools import protoc

    well_known = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            PROTO_FILE,
        ]
        code = protoc.main(args)
        if code != 0:
            raise RuntimeError(f"protoc failed with status {code} on {PROTO_ROOT / PROTO_FILE}")
        produced = Path(tmp) / Path(PROTO_FILE).parent
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
            text = (produced / f"{MODULE}{suffix}").read_text()
            text = text.replace(
                f"from slprnet.v1 import {MODULE}_pb2", f"from {target.package} import {MODULE}_pb2"
            )
            path = out_dir / f"{MODULE}{suffix}"
            path.write_text(target.header + text)
            written.append(path)
    init = out_dir / "__init__.py"
    init.write_text(target.init_text)
    written.append(init)
    return sorted(written)


def differences(target: Target = SERVICE) -> list[str]:
    """Names of ``target``'s generated files that differ from (or are missing in) its committed folder."""
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp), target)
        return [
            path.name
            for path in fresh
            if not (target.out_dir / path.name).is_file()
            or (target.out_dir / path.name).read_bytes() != path.read_bytes()
        ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail when committed code is stale")
    args = parser.parse_args(argv)
    if args.check:
        status = 0
        for target in TARGETS:
            stale = differences(target)
            if stale:
                print(f"{target.name} is stale: {stale}; run {COMMAND}", file=sys.stderr)
                status = 1
            else:
                print(f"{target.name} is up to date")
        return status
    for target in TARGETS:
        for path in generate(target.out_dir, target):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
