"""Regenerate (or check) the Zenoh configs of the compose deployment.

Writes these files, all built by :func:`dagcraft.bus.config_json` (so they keep the project's
network rule: multicast scouting off, gossip off, only explicit ``tcp/HOST:PORT`` endpoints):

* ``deploy/zenoh/router.json5``: the ``zenohd`` router (``zenohd -c /etc/zenoh/router.json5``),
  mode ``router``, listening on ``tcp/0.0.0.0:7447``. The wildcard address is deliberate and
  explicit: the router runs inside the private ``dagcraft`` compose network, where the services
  reach it as ``zenohd:7447``; on the host, compose publishes the port on 127.0.0.1 only.
* ``deploy/zenoh/client.json5``: a client of that router (mode ``client``, connecting to
  ``tcp/zenohd:7447``), for tools run inside the compose network
  (``zenoh.Config.from_file("deploy/zenoh/client.json5")``). The dagcraft services themselves
  build the same config from ``--connect tcp/zenohd:7447``.
* ``deploy/zenoh/secure/``: for a multi-host deployment: ``router.json5`` (TLS listener,
  user/password authentication, an access-control list that gives each service only its own
  topics: :data:`PERMISSIONS`) and ``client-<user>.json5`` per service (TLS verified against
  the run's CA, its user; the password is a placeholder). tests/test_zenoh_security.py builds
  the same configs with a test CA and shows what they refuse.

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


# ---- multi-host: usrpwd + ACL + TLS (deploy/zenoh/secure/) -------------------------------------
#: Where the secure configs expect their files inside a container (mounted, never committed).
SECRETS_DIR = "/etc/dagcraft/zenoh"
#: The Zenoh users: one per service kind, plus the launcher/operator (sends Control).
USERS = ("sim", "learner", "commander", "monitor", "launcher")
_R = "dagcraft/*"  # any run
#: What each user may publish (router ingress "put") and receive (subscribe + egress "put").
#: The sim cannot publish policy weights or assignments, the commander no rollouts, etc.
PERMISSIONS: dict[str, dict[str, list[str]]] = {
    "sim": {
        "publish": [f"{_R}/sim/*/rollout", f"{_R}/sim/*/inventory", f"{_R}/sim/*/episode",
                    f"{_R}/sim/*/frame", f"{_R}/sim-$*/heartbeat"],
        "receive": [f"{_R}/learner/policy", f"{_R}/commander/assignment/*",
                    f"{_R}/commander/weights", f"{_R}/control"],
    },
    "learner": {
        "publish": [f"{_R}/world", f"{_R}/learner/policy", f"{_R}/learner/stats",
                    f"{_R}/learner/heartbeat", f"{_R}/control"],
        "receive": [f"{_R}/sim/*/rollout", f"{_R}/control"],
    },
    "commander": {
        "publish": [f"{_R}/commander/assignment/*", f"{_R}/commander/query_log",
                    f"{_R}/commander/weights", f"{_R}/commander/heartbeat"],
        "receive": [f"{_R}/sim/*/inventory", f"{_R}/learner/stats", f"{_R}/control"],
    },
    "monitor": {
        "publish": [f"{_R}/monitor/heartbeat"],
        "receive": ["dagcraft/**"],
    },
    "launcher": {
        "publish": [f"{_R}/control"],
        "receive": [f"{_R}/*/heartbeat", f"{_R}/learner/stats"],
    },
}  # fmt: skip


def access_control() -> dict:
    """Zenoh 1.10 ``access_control``: deny by default; per user, allow ``put`` in (publish) and
    ``declare_subscriber`` in + ``put`` out (receive) on its own keys only.

    Every user may also *learn of* subscriptions (``declare_subscriber`` egress on
    ``dagcraft/**``): a Zenoh client sends a put only when it knows of a matching subscriber,
    so without it the monitor's ``dagcraft/<run>/**`` would never receive the sims' frames.
    That leaks which keys are subscribed, never data: the puts stay filtered.
    """
    rules = [{"id": "learn-subscriptions", "permission": "allow", "flows": ["egress"],
              "messages": ["declare_subscriber"], "key_exprs": ["dagcraft/**"]}]  # fmt: skip
    subjects, policies = [], []
    for user, perms in PERMISSIONS.items():
        rules.append(
            {
                "id": f"{user}-publish",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": perms["publish"],
            }
        )
        # receiving = declaring a subscriber (in) and being sent the puts (out); never "put in"
        rules.append(
            {
                "id": f"{user}-subscribe",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["declare_subscriber"],
                "key_exprs": perms["receive"],
            }
        )
        rules.append({"id": f"{user}-receive", "permission": "allow", "flows": ["egress"],
                      "messages": ["put"], "key_exprs": perms["receive"]})  # fmt: skip
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user],
                         "rules": ["learn-subscriptions", f"{user}-publish", f"{user}-subscribe",
                                   f"{user}-receive"]})  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}  # fmt: skip


def secure_router(listen: str, secrets_dir: str = SECRETS_DIR) -> str:
    """The router of a multi-host run: TLS listener, usrpwd users from a dictionary file
    (``user:password`` lines), the ACL. ``secrets_dir`` holds ``ca.pem``, ``router.pem``,
    ``router.key`` and ``passwords.txt``."""
    extra = {
        "transport/auth/usrpwd/dictionary_file": f"{secrets_dir}/passwords.txt",
        "transport/link/tls": {
            "root_ca_certificate": f"{secrets_dir}/ca.pem",
            "listen_certificate": f"{secrets_dir}/router.pem",
            "listen_private_key": f"{secrets_dir}/router.key",
        },
        "access_control": access_control(),
    }
    return config_json(mode="router", listen=[listen], extra=extra)


def secure_client(user: str, connect: str, password: str, secrets_dir: str = SECRETS_DIR) -> str:
    """A service's client config: TLS to the router (verified against the CA), its user."""
    extra = {
        "transport/auth/usrpwd": {"user": user, "password": password},
        "transport/link/tls/root_ca_certificate": f"{secrets_dir}/ca.pem",
    }
    return config_json(mode="client", connect=[connect], extra=extra)


def generate() -> dict[str, str]:
    """{file name: text} of every config, freshly built (paths relative to deploy/zenoh/).

    The committed secure client configs hold a placeholder password: the real ones (and
    ``passwords.txt``, the CA and the router's key) are made per deployment and mounted at
    :data:`SECRETS_DIR`; nothing secret is in the repository.
    """
    out = {
        "router.json5": config_json(mode="router", listen=[f"tcp/0.0.0.0:{PORT}"]),
        "client.json5": config_json(mode="client", connect=[f"tcp/{ROUTER_HOST}:{PORT}"]),
        "secure/router.json5": secure_router(f"tls/0.0.0.0:{PORT}"),
    }
    for user in USERS:
        out[f"secure/client-{user}.json5"] = secure_client(
            user, f"tls/{ROUTER_HOST}:{PORT}", "CHANGE-ME"
        )
    return out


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
        print("gen_zenoh_configs: deploy/zenoh/ up to date")
        return 0
    for name, text in fresh.items():
        (OUT_DIR / name).parent.mkdir(parents=True, exist_ok=True)
        (OUT_DIR / name).write_text(text, encoding="utf-8")
    print(f"gen_zenoh_configs: wrote {', '.join(f'deploy/zenoh/{n}' for n in fresh)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
