"""The compose deployment: docker-compose.yml, Dockerfile, the Zenoh and Prometheus configs.

No Docker engine is needed. The compose file is validated with ``docker-compose config``
(Debian package ``docker-compose``) and the Prometheus config with ``promtool`` (package
``prometheus``); each of those checks is skipped when its tool is not installed. The rest reads
the files: every dagcraft service's command runs ``--help`` of the very module it names and uses
only the flags that module has, every published port is on 127.0.0.1, the Zenoh configs keep
the network rule and are what ``scripts/gen_zenoh_configs.py`` generates.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from functools import cache
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from dagcraft.bus import check_endpoint
from dagcraft.service import parse_service_args

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker-compose.yml"
ZENOH_DIR = ROOT / "deploy" / "zenoh"
PROMETHEUS = ROOT / "prometheus" / "prometheus.yml"
DAGCRAFT_SERVICES = ("monitor", "commander", "learner", "sim")  # started by default
PROFILES = {"ollama": ["llm"], "ollama-pull": ["llm"], "sim-1": ["two-sims"]}
ROUTER = "zenohd"
LOOPBACK = "127.0.0.1"


@cache
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))


def services() -> dict[str, dict[str, Any]]:
    return compose()["services"]


def built_services() -> list[str]:
    """The services that run this repository's image."""
    return [name for name, svc in services().items() if svc.get("image") == "dagcraft:latest"]


def dagcraft_services(profiles: tuple[str, ...] = ()) -> list[str]:
    """The dagcraft services (``python -m dagcraft.services...``) started with ``profiles``."""
    return [n for n in built_services() if command(n)[:2] == ["python", "-m"]
            and set(services()[n].get("profiles", [])) <= set(profiles)]  # fmt: skip


def interpolate(value: str, env: dict[str, str] | None = None) -> str:
    """Compose's ``${VAR:-default}`` / ``${VAR}`` with ``env`` (default: none set)."""
    env = env or {}
    return re.sub(r"\$\{(\w+)(?::-([^}]*))?\}",
                  lambda m: env.get(m[1]) or (m[2] or ""), value)  # fmt: skip


def command(name: str, env: dict[str, str] | None = None) -> list[str]:
    cmd = services()[name]["command"]
    cmd = shlex.split(cmd) if isinstance(cmd, str) else [str(c) for c in cmd]
    return [interpolate(c, env) for c in cmd]


def module_and_args(name: str, env: dict[str, str] | None = None) -> tuple[str, list[str]]:
    cmd = command(name, env)
    assert cmd[:2] == ["python", "-m"], f"{name}: command {cmd} is not `python -m <module> ...`"
    return cmd[2], cmd[3:]


def depends_on(name: str) -> set[str]:
    deps = services()[name].get("depends_on", [])
    return set(deps)  # a list of names, or a mapping name -> {condition: ...}


# ---- the compose file -------------------------------------------------------------------------


def _compose_cli() -> list[str] | None:
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.mark.parametrize("profile", [None, "llm", "two-sims"])
def test_compose_config_is_valid(profile: str | None) -> None:
    cli = _compose_cli()
    if cli is None:
        pytest.skip("docker-compose is not installed (apt-get install docker-compose; CI has it)")
    args = [*cli, "-f", str(COMPOSE)]
    if profile:
        args += ["--profile", profile]
    env = {**os.environ, "DAGCRAFT_TOKEN": "test-token"}  # required by the compose file
    proc = subprocess.run([*args, "config", "-q"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, check=False, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr or proc.stdout


def test_local_override_is_valid_and_swaps_only_images() -> None:
    """docker-compose.local.yml (no registry): the router from the dagcraft image on the same
    generated config, Debian's Prometheus, Grafana left out; nothing else changes."""
    local = yaml.safe_load((ROOT / "docker-compose.local.yml").read_text(encoding="utf-8"))
    assert set(local["services"]) == {ROUTER, "prometheus", "grafana"}
    zenohd = local["services"][ROUTER]
    assert zenohd["image"] == "dagcraft:latest"
    assert zenohd["command"] == ["dagcraft", "router", "--config", "/etc/zenoh/router.json5"]
    assert local["services"]["prometheus"] == {"image": "dagcraft-prometheus:local"}
    assert local["services"]["grafana"] == {"profiles": ["grafana"]}
    cli = _compose_cli()
    if cli is None:
        pytest.skip("docker-compose is not installed (apt-get install docker-compose; CI has it)")
    env = {**os.environ, "DAGCRAFT_TOKEN": "test-token"}
    proc = subprocess.run([*cli, "-f", str(COMPOSE), "-f", str(ROOT / "docker-compose.local.yml"),
                           "config", "-q"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=False, env=env)  # fmt: skip
    assert proc.returncode == 0, proc.stderr or proc.stdout


def test_compose_requires_the_token() -> None:
    """No default token: without DAGCRAFT_TOKEN compose refuses, naming the variable."""
    cli = _compose_cli()
    if cli is None:
        pytest.skip("docker-compose is not installed (apt-get install docker-compose; CI has it)")
    env = {k: v for k, v in os.environ.items() if k != "DAGCRAFT_TOKEN"}
    proc = subprocess.run([*cli, "-f", str(COMPOSE), "config", "-q"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False, env=env)  # fmt: skip
    assert proc.returncode != 0
    assert "set DAGCRAFT_TOKEN" in proc.stderr + proc.stdout


def test_every_dagcraft_service_gets_the_token_from_the_environment() -> None:
    for name in DAGCRAFT_SERVICES:
        env = services()[name].get("environment", {})
        assert env.get("DAGCRAFT_TOKEN", "").startswith("${DAGCRAFT_TOKEN:?"), name


def test_expected_services() -> None:
    assert dagcraft_services() == list(DAGCRAFT_SERVICES)
    assert dagcraft_services(("two-sims",)) == [*DAGCRAFT_SERVICES, "sim-1"]
    assert {ROUTER, "prometheus", "grafana", "ollama", "runs-init"} <= set(services())
    # built once, by the first service that runs the image (runs-init)
    assert [n for n, s in services().items() if "build" in s] == ["runs-init"]
    assert services()["runs-init"]["build"] == "."


def test_pinned_images() -> None:
    """Every image a registry serves names a version; only the local build is :latest."""
    for name, svc in services().items():
        image = svc["image"]
        if image == "dagcraft:latest":
            continue
        repo, _, tag = image.rpartition(":")
        assert repo and tag and tag != "latest", f"{name}: image {image} is not pinned"
    assert services()[ROUTER]["image"] == "eclipse/zenoh:1.10.2"  # the Python package's version


def test_restart_policies_and_healthchecks() -> None:
    for name in dagcraft_services(("two-sims",)):
        svc = services()[name]
        assert svc["restart"] == "on-failure", name  # a crash restarts, a finished run stays down
        bus_name = f"sim-{parse_service_args(name, module_and_args(name)[1]).worker}" if (
            name.startswith("sim")) else name  # fmt: skip
        assert svc["healthcheck"]["test"] == ["CMD", "dagcraft", "health", "--service", bus_name]
        assert svc["environment"]["DAGCRAFT_HEALTH_DIR"] == "/tmp/dagcraft-health"
    for name in (ROUTER, "prometheus", "grafana", "ollama"):
        assert services()[name]["restart"] == "unless-stopped", name


@pytest.mark.parametrize("name", [*DAGCRAFT_SERVICES, "sim-1"])
def test_command_uses_only_real_flags(name: str) -> None:
    module, args = module_and_args(name)
    proc = subprocess.run(
        [sys.executable, "-m", module, "--help"],
        cwd=ROOT, capture_output=True, text=True, timeout=180, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, f"{module} --help failed:\n{proc.stderr}"
    flags = [a for a in args if a.startswith("--")]
    assert flags, f"{name}: the command passes no flags"
    for flag in flags:
        flag = flag.split("=", 1)[0]
        assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", proc.stdout), (
            f"{name}: {flag} is not an option of {module} (see its --help)"
        )
    # and the values parse as the project's service config
    cfg = parse_service_args(name, args)
    assert cfg.run_id == "compose"
    assert cfg.config == "configs/hrl_oracle.yaml"
    assert (ROOT / cfg.config).is_file()
    assert cfg.run_dir == "/app/runs/compose"
    check_endpoint(cfg.connect)
    assert cfg.connect == f"tcp/{ROUTER}:7447"


def test_module_names_match_services() -> None:
    for name in [*DAGCRAFT_SERVICES, "sim-1"]:
        module, _ = module_and_args(name)
        assert module == f"dagcraft.services.{name.split('-')[0]}.service"


@pytest.mark.parametrize(
    ("profiles", "env", "n"), [((), {}, 1), (("two-sims",), {"DAGCRAFT_SIM_WORKERS": "2"}, 2)]
)
def test_sim_workers_agree(profiles, env, n) -> None:
    names = dagcraft_services(profiles)
    cfgs = {name: parse_service_args(name, module_and_args(name, env)[1]) for name in names}
    counts = {cfg.sim_workers for cfg in cfgs.values()}
    assert counts == {n}, f"--sim-workers differs between services: {counts}"
    sims = [name for name in cfgs if module_and_args(name)[0] == "dagcraft.services.sim.service"]
    assert sorted(cfgs[s].worker for s in sims) == list(range(n)), "one sim per --worker index"
    assert "--worker" in command("sim") and cfgs["sim"].worker == 0
    # the config every service reads is one setting, the same for all
    assert {c.config for c in cfgs.values()} == {"configs/hrl_oracle.yaml"}
    others = {parse_service_args(m, module_and_args(m, {"DAGCRAFT_CONFIG": "configs/x.yaml"})[1]
                                 ).config for m in names}  # fmt: skip
    assert others == {"configs/x.yaml"}


def test_startup_order() -> None:
    """The router and runs-init, then the monitor, then (once the monitor is healthy: its
    recorder subscribed) the others, so the recording holds every message."""
    mon = services()["monitor"]["depends_on"]
    assert mon[ROUTER] == {"condition": "service_started"}
    assert mon["runs-init"] == {"condition": "service_completed_successfully"}
    for name in dagcraft_services(("two-sims",)):
        if name != "monitor":
            assert services()[name]["depends_on"] == {"monitor": {"condition": "service_healthy"}}


def test_run_volumes() -> None:
    for name in ("learner", "monitor", "runs-init"):
        assert "./runs:/app/runs" in services()[name].get("volumes", []), name
    # a fresh clone has no ./runs: Docker makes it as root; runs-init gives runs/compose to the
    # services' uid before any of them starts
    init = services()["runs-init"]
    assert init["user"] == "root" and init["network_mode"] == "none"
    assert "chown" in " ".join(command("runs-init")) and "/app/runs/compose" in command(
        "runs-init")[-1]  # fmt: skip


def _host_ip(port: Any) -> str | None:
    """The host address a port mapping binds (None: every interface)."""
    if isinstance(port, dict):  # long syntax; without host_ip it binds every interface
        return port.get("host_ip")
    spec = str(port).split("/", 1)[0]  # drop "/tcp"
    if spec.startswith("["):  # "[::1]:8080:80"
        return spec[1 : spec.index("]")]
    pieces = spec.split(":")
    return pieces[0] if len(pieces) == 3 else None  # "80" and "8080:80" bind every interface


def test_host_ports_on_loopback_only() -> None:
    published = 0
    for name, svc in services().items():
        assert svc.get("network_mode") != "host", f"{name} uses the host network"
        for port in svc.get("ports", []):
            assert _host_ip(port) == LOOPBACK, f"{name}: port {port!r} is not bound on {LOOPBACK}"
            published += 1
    assert published >= 4
    assert services()[ROUTER]["ports"] == ["127.0.0.1:7447:7447"]


def test_private_network() -> None:
    net = compose()["networks"]["dagcraft"]
    assert net.get("driver", "bridge") == "bridge"
    assert not net.get("external")
    for name, svc in services().items():
        if name == "runs-init":  # no network at all
            assert svc["network_mode"] == "none"
            continue
        assert "dagcraft" in svc.get("networks", []), f"{name} is not on the dagcraft network"


def test_profiles() -> None:
    """Ollama (and its model pull) only with --profile llm, the second sim with two-sims."""
    profiled = {n: s["profiles"] for n, s in services().items() if s.get("profiles")}
    assert profiled == PROFILES
    pull = services()["ollama-pull"]
    assert pull["environment"]["OLLAMA_HOST"] == "ollama:11434"
    assert pull["entrypoint"][:2] == ["ollama", "pull"]


def test_llm_config_points_at_the_compose_ollama() -> None:
    from dagcraft.config import load_config

    cfg = load_config(ROOT / "configs" / "hrl_ollama.yaml")
    assert cfg.commander.backend == "ollama"
    assert cfg.commander.host == "http://ollama:11434"
    assert cfg.commander.fallback in ("previous", "oracle")  # trains on while the model is absent


def test_observability_services() -> None:
    prom, graf = services()["prometheus"], services()["grafana"]
    assert "./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro" in prom["volumes"]
    assert prom["ports"] == ["127.0.0.1:9090:9090"]
    assert "./grafana/provisioning:/etc/grafana/provisioning:ro" in graf["volumes"]
    assert graf["ports"] == ["127.0.0.1:3000:3000"]
    assert services()["ollama"]["ports"] == ["127.0.0.1:11434:11434"]


# ---- Zenoh configs ----------------------------------------------------------------------------


def _zenoh(name: str) -> dict[str, Any]:
    return json.loads((ZENOH_DIR / name).read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", ["router.json5", "client.json5"])
def test_zenoh_config_keeps_the_network_rule(name: str) -> None:
    cfg = _zenoh(name)
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert cfg["scouting"]["gossip"]["enabled"] is False
    for section in ("listen", "connect"):
        for ep in cfg[section]["endpoints"]:
            check_endpoint(ep)  # explicit tcp/HOST:PORT, nothing else
    zenoh.Config.from_file(str(ZENOH_DIR / name))  # and Zenoh accepts it


def test_router_and_client_configs() -> None:
    router, client = _zenoh("router.json5"), _zenoh("client.json5")
    assert router["mode"] == "router"
    assert router["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert router["connect"]["endpoints"] == []
    assert client["mode"] == "client"
    assert client["listen"]["endpoints"] == []
    assert client["connect"]["endpoints"] == [f"tcp/{ROUTER}:7447"]
    # the compose router runs this very file
    zenohd = services()[ROUTER]
    assert command(ROUTER) == ["-c", "/etc/zenoh/router.json5"]
    assert "./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro" in zenohd["volumes"]


def test_zenoh_configs_are_generated() -> None:
    proc = subprocess.run(
        [sys.executable, "scripts/gen_zenoh_configs.py", "--check"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr


# ---- Prometheus -------------------------------------------------------------------------------


def test_prometheus_scrapes_every_service() -> None:
    cfg = yaml.safe_load(PROMETHEUS.read_text(encoding="utf-8"))
    assert cfg["global"]["scrape_interval"] == "5s"
    jobs = {job["job_name"]: job for job in cfg["scrape_configs"]}
    for name in DAGCRAFT_SERVICES:
        job = jobs[name]
        assert job["metrics_path"] == "/metrics/"  # the ASGI app redirects /metrics
        targets = [t for sc in job["static_configs"] for t in sc["targets"]]
        assert targets, name
        for target in targets:
            host, _, port = target.rpartition(":")
            assert host in services(), f"{name}: target {target} is no compose service"
            assert port.isdigit()


def test_promtool_check_config() -> None:
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool is not installed (apt-get install prometheus)")
    proc = subprocess.run(
        [promtool, "check", "config", str(PROMETHEUS)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr


# ---- the image ----------------------------------------------------------------------------------


def _dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) per instruction, continuation lines joined."""
    text = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            instr, _, rest = line.partition(" ")
            out.append((instr.upper(), rest.strip()))
    return out


def test_dockerfile() -> None:
    instrs = _dockerfile()
    assert instrs[0] == ("ARG", "BASE_IMAGE=python:3.11-slim")
    assert instrs[1] == ("FROM", "${BASE_IMAGE}")
    assert not [a for i, a in instrs if i == "ENTRYPOINT"], "compose commands are `python -m ...`"
    users = [a for i, a in instrs if i == "USER"]
    assert users and users[-1] not in ("root", "0"), "the services must not run as root"
    # offline from the wheelhouse when it has the project's wheel, else from the index with
    # torch's CPU builds (the only host the Dockerfile names)
    run = next(a for i, a in instrs if i == "RUN" and "pip install" in a)
    assert "--no-index --find-links /wheelhouse dagcraft" in run
    assert '--extra-index-url "${TORCH_INDEX}" .' in run
    assert ("ARG", "TORCH_INDEX=https://download.pytorch.org/whl/cpu") in instrs
    hosts = set(re.findall(r"://([^/\s]+)", (ROOT / "Dockerfile").read_text(encoding="utf-8")))
    assert hosts == {"download.pytorch.org"}, hosts
    assert ("COPY", "wheelhouse /wheelhouse") in instrs
    assert (ROOT / "wheelhouse" / "README.md").is_file()  # so the COPY works on a fresh clone
    for i, a in instrs:
        if i == "COPY":
            *sources, _ = a.split()
            for src in sources:
                assert (ROOT / src).exists(), f"COPY {src}: no such path"
    # The services run from the last WORKDIR: it must hold configs/ and no source dagcraft/
    # (which would shadow the installed package, whose dagcraft.services is folder services/).
    last = max(n for n, (i, _) in enumerate(instrs) if i == "WORKDIR")
    assert instrs[last] == ("WORKDIR", "/app")
    after = [a for i, a in instrs[last:] if i == "COPY"]
    assert "configs configs" in after
    assert not [a for a in after if a.split()[0] in ("dagcraft", ".")]


def test_dockerignore() -> None:
    ignored = {
        line.strip()
        for line in (ROOT / ".dockerignore").read_text(encoding="utf-8").splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert {".venv", "runs", ".git", "**/__pycache__"} <= ignored
    copied = {a.split()[0] for i, a in _dockerfile() if i == "COPY"}
    assert not copied & ignored, f"the Dockerfile copies ignored paths: {copied & ignored}"
