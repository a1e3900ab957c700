"""Regenerate (or check) the Zenoh configs of the compose deployment.

Writes two files, both built by :func:`dagcraft.bus.config_json` (so they keep the project's
network rule: multicast scouting off, gossip off, only explicit ``tcp/HOST:PORT`` endpoints):

* ``deploy/zenoh/router.json5``: the ``zenohd`` router (``zenohd -c /etc/zenoh/router.json5``),
  mode ``router``, listening on ``tcp/0.0.0.0:7447``. The wildcard address is deliberate and
  explicit: the router runs inside the private ``dagcraft`` compose network, where the services
  reach it as ``zenohd:7447``; on the host, compose publishes the port on 127.0.0.1 only.
* ``deploy/zenoh/client.json5``: a client of that router (mode ``client``, connecting to
  ``tcp/zenohd:7447``), for tools run inside the compose network
  (``zenoh.Config.from_file("deploy/zenoh/client.json5")``). The dagcraft services themselves
  build the same config from ``--connect tcp/zenohd:7447``.

The files are plain JSON, which is valid JSON5.

Usage::

    python scripts/gen_zenoh_configs.py          # (re)write deploy/zenoh/*.json5
    python scripts/gen_zenoh_configs.py --check  # exit 1 if the committed files are stale
"""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

from dagcraft.bus import config_json

ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = ROOT / "deploy" / "zenoh"
ROUTER_HOST = "zenohd"  # the router's service name in docker-compose.yml
PORT = 7447


def generate() -> dict[str, str]:
    """{file name: text} of every config, freshly built."""
    return {
        "router.json5": config_json(mode="router", listen=[f"tcp/0.0.0.0:{PORT}"]),
        "client.json5": config_json(mode="client", connect=[f"tcp/{ROUTER_HOST}:{PORT}"]),
    }


def check(fresh: dict[str, str], out_dir: Path = OUT_DIR) -> list[str]:
    """A short diff per stale or missing file (empty when everything is up to date)."""
    problems: list[str] = []
    for name, text in fresh.items():
        path = out_dir / name
        committed = path.read_text(encoding="utf-8") if path.exists() else None
        if committed == text:
            continue
        if committed is None:
            problems.append(f"{name}: missing")
            continue
        diff = difflib.unified_diff(
            committed.splitlines(),
            text.splitlines(),
            fromfile=f"deploy/zenoh/{name} (committed)",
            tofile=f"deploy/zenoh/{name} (generated)",
            lineterm="",
        )
        problems += [f"{name}: differs", *list(diff)[:40]]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="do not write; exit 1 if deploy/zenoh/*.json5 differ from fresh output",
    )
    args = parser.parse_args(argv)
    fresh = generate()
    if args.check:
        problems = check(fresh)
        if problems:
            print(
                "gen_zenoh_configs: deploy/zenoh/ is STALE; run "
                "`python scripts/gen_zenoh_configs.py` and commit the result",
                file=sys.stderr,
            )
            print("\n".join(problems), file=sys.stderr)
            return 1
        print("gen_zenoh_configs: deploy/zenoh/{router,client}.json5 up to date")
        return 0
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    for name, text in fresh.items():
        (OUT_DIR / name).write_text(text, encoding="utf-8")
    print("gen_zenoh_configs: wrote deploy/zenoh/router.json5, deploy/zenoh/client.json5")
    return 0


if __name__ == "__main__":
    sys.exit(main())
