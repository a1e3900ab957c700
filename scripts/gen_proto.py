"""Regenerate (or check) the Python code for proto/dagcraft/v1/dagcraft.proto.

Runs ``python -m grpc_tools.protoc -I proto --python_out=TMP --pyi_out=TMP
proto/dagcraft/v1/dagcraft.proto`` and copies ``TMP/dagcraft/v1/dagcraft_pb2.py`` and
``dagcraft_pb2.pyi`` to ``proto/``, the folder installed as ``dagcraft.proto``.

One rewrite is applied to the generated ``.py``: protoc names the module after the proto package
(``dagcraft.v1.dagcraft_pb2``), which does not exist here, so classes would get an unimportable
``__module__`` and could not be pickled. The module name is replaced by the real import path
``dagcraft.proto.dagcraft_pb2``.

Usage::

    python scripts/gen_proto.py          # regenerate proto/dagcraft_pb2.py(.pyi)
    python scripts/gen_proto.py --check  # exit 1 if the committed files are stale
"""

from __future__ import annotations

import argparse
import difflib
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO_DIR = ROOT / "proto"
PROTO_FILE = "dagcraft/v1/dagcraft.proto"
GENERATED = ("dagcraft_pb2.py", "dagcraft_pb2.pyi")
PROTOC_MODULE = "dagcraft.v1.dagcraft_pb2"
IMPORT_MODULE = "dagcraft.proto.dagcraft_pb2"
MAX_DIFF_LINES = 40


def generate(out_dir: Path) -> dict[str, str]:
    """Run protoc into ``out_dir`` and return {file name: final text} of the generated files."""
    cmd = [
        sys.executable,
        "-m",
        "grpc_tools.protoc",
        "-I",
        "proto",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"proto/{PROTO_FILE}",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(
            f"protoc failed (exit {proc.returncode}): {proc.stderr.strip() or proc.stdout.strip()}"
        )
    gen_dir = out_dir / Path(PROTO_FILE).parent
    texts: dict[str, str] = {}
    for name in GENERATED:
        text = (gen_dir / name).read_text(encoding="utf-8")
        if name.endswith(".py"):
            text = fix_module_name(text)
        texts[name] = text
    return texts


def fix_module_name(text: str) -> str:
    """Point the generated classes' ``__module__`` at the real import path."""
    old, new = f"'{PROTOC_MODULE}'", f"'{IMPORT_MODULE}'"
    if old not in text:
        raise RuntimeError(f"generated code does not name module {old}; update gen_proto.py")
    return text.replace(old, new)


def diff_summary(name: str, committed: str | None, fresh: str) -> list[str]:
    """A short unified diff of the committed file against the freshly generated one."""
    if committed is None:
        return [f"{name}: missing (run scripts/gen_proto.py)"]
    diff = list(
        difflib.unified_diff(
            committed.splitlines(),
            fresh.splitlines(),
            fromfile=f"proto/{name} (committed)",
            tofile=f"proto/{name} (generated)",
            lineterm="",
        )
    )
    changed = sum(1 for line in diff if line[:1] in "+-" and line[:3] not in ("+++", "---"))
    lines = [f"{name}: {changed} changed line(s)"]
    lines += [line[:200] for line in diff[:MAX_DIFF_LINES]]
    if len(diff) > MAX_DIFF_LINES:
        lines.append(f"... ({len(diff) - MAX_DIFF_LINES} more diff lines)")
    return lines


def check(fresh: dict[str, str]) -> list[str]:
    """Return a diff summary per stale file (empty when everything is up to date)."""
    problems: list[str] = []
    for name, text in fresh.items():
        path = PROTO_DIR / name
        committed = path.read_text(encoding="utf-8") if path.exists() else None
        if committed != text:
            problems += diff_summary(name, committed, text)
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="do not write; exit 1 if proto/dagcraft_pb2.py(.pyi) differ from fresh output",
    )
    args = parser.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="gen_proto_") as tmp:
            fresh = generate(Path(tmp))
    except (RuntimeError, OSError) as exc:
        print(f"gen_proto: {exc}", file=sys.stderr)
        return 2
    if args.check:
        problems = check(fresh)
        if problems:
            print(
                f"gen_proto: generated code is STALE relative to proto/{PROTO_FILE}; "
                "run `python scripts/gen_proto.py` and commit the result",
                file=sys.stderr,
            )
            print("\n".join(problems), file=sys.stderr)
            return 1
        print(f"gen_proto: proto/{', proto/'.join(GENERATED)} up to date")
        return 0
    for name, text in fresh.items():
        (PROTO_DIR / name).write_text(text, encoding="utf-8")
    print(f"gen_proto: wrote proto/{', proto/'.join(GENERATED)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
