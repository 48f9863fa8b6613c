"""Builds the package with the miles.v1 stubs generated from the repository's proto/ (or
$MILES_PROTO) by grpcio-tools: they are never committed, so they always match the contract."""

import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PROTO = Path(os.environ.get("MILES_PROTO", HERE.parent.parent / "proto"))


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        import grpc_tools
        from grpc_tools import protoc

        protos = sorted(str(p.relative_to(PROTO)) for p in (PROTO / "miles" / "v1").glob("*.proto"))
        if not protos:
            raise SystemExit(f"no .proto files under {PROTO}/miles/v1 (set MILES_PROTO)")
        include = Path(grpc_tools.__file__).parent / "_proto"
        out = self.build_lib
        code = protoc.main(
            ["protoc", f"-I{PROTO}", f"-I{include}", f"--python_out={out}", f"--grpc_python_out={out}"]
            + protos
        )
        if code != 0:
            raise SystemExit(f"protoc failed on {PROTO} ({code})")


setup(cmdclass={"build_py": BuildWithStubs})
