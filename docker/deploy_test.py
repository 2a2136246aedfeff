"""`make deploy-test`: build the images and run the compose stack under podman, checked from the host.

It builds a base image from Debian packages (mmdebstrap; no image registry is needed), the
wheelhouse (`pip wheel .` with the host's pip configuration) and the three images through
podman-compose, then brings up docker/compose.yaml with the router stand-in of
compose.python-router.yaml (the secured Zenoh profile, as shipped) and checks, from the host,
through the published router port:

- the service's status with the operator identity (`apc ctl status`); commands reach the
  emulator (its own counters, plant/<id>/status); an operator request applies, a viewer's is
  dropped by the router (`apc ctl` exit 5) and changes nothing;
- the viewer's web page answers on 127.0.0.1:9090, its gRPC proxy accepts on 9876;
- inside the containers: the main process runs as uid 10001, and nothing but the state
  directory is writable;
- `kill -9` of the service's process: the restart policy brings it back, with the setpoint
  of the request accepted just before the kill and the event log continued (ids 1..N, no gap);
- `down` then `up` keeps the state; the pair override (compose.pair.yaml) gives a primary and an
  in-sync standby, and `kill -9` of the primary hands over within 2 plant steps (the plant's own
  steps_by_epoch) with a request accepted just before the kill in force; the killed one rejoins
  as standby; `down -v` removes the volumes and the next `up` starts from no state.

It prints a line per check, then one line of figures, and exits 1 at the first failure (2 when
the machine lacks what it needs). Everything podman keeps (images, containers, volumes, networks)
lives under the work directory, with the podman settings this machine needs in its own
containers.conf (CONTAINERS_CONF): the user's podman configuration and storage are not used.

    .venv/bin/python docker/deploy_test.py [--work DIR] [--keep] [--reuse]

Run as root (rootful podman; mmdebstrap). A Python script rather than shell: the checks query
Zenoh and read JSON, and it runs in the project's venv beside `apc ctl`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
ZENOH_DIR = DOCKER / "zenoh"
APC = Path(sys.executable).with_name("apc")

PROJECT = "apc"  # podman-compose 1.0.3 ignores compose.yaml's `name:`; -p gives the same one
PLANT = "csth"
ROUTER = "tcp/127.0.0.1:7447"  # the router's published port, as operators' tools reach it
PORTS = (7447, 9090, 9876)
BASE_IMAGE = "localhost/apc-base:bookworm"
SINGLE = ("compose.yaml", "compose.python-router.yaml")
PAIR = ("compose.yaml", "compose.pair.yaml", "compose.python-router.yaml")
STATE_UID = 10001
# The settings podman needs on this kind of machine (docs/deploy.md): runc, as crun refuses its
# hybrid cgroups; cgroupfs, as there is no systemd to manage cgroups; explicit limits, as the
# defaults (the host's) are refused by runc here. All paths are the test's own.
CONTAINERS_CONF = """\
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=4096:4096"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
tmp_dir = "{tmp}"

[network]
network_config_dir = "{networks}"
"""
STORAGE_CONF = """\
[storage]
driver = "overlay"
graphroot = "{graph}"
runroot = "{run}"
"""
# Podman mounts a tmpfs on /tmp, /var/tmp and /run of a read-only container; docker does not.
# Without them the check below sees what compose.yaml's read_only gives under docker.
COMPOSE_RUN_ARGS = "--podman-run-args=--read-only-tmpfs=false"

# Run inside a container (as the image's user): the main process's ids, and every path outside
# /proc, /sys and /dev that this user may write (access(2) says no on a read-only file system).
INSIDE = r"""
import json, os
ids = {k: v.split() for k, v in (ln.split(":", 1) for ln in open("/proc/1/status")) if k in ("Uid", "Gid")}
writable = []
for root, dirs, files in os.walk("/"):
    if root in ("/proc", "/sys", "/dev"):
        dirs[:] = []
        continue
    for p in [root] + [os.path.join(root, n) for n in dirs + files]:
        if not os.path.islink(p) and os.access(p, os.W_OK):
            writable.append(p)
print(json.dumps({"ids": ids, "writable": sorted(set(writable))}))
"""


class CheckError(Exception):
    """A check failed: the message says what was expected and what was found."""


class UnfitError(Exception):
    """This machine lacks what the test needs (exit 2)."""


@dataclass
class Run:
    work: Path
    keep: bool
    reuse: bool
    env: dict[str, str] = field(default_factory=dict)
    figures: dict[str, str] = field(default_factory=dict)
    passed: list[str] = field(default_factory=list)
    downs: int = 0
    t0: float = field(default_factory=time.monotonic)

    @property
    def logs(self) -> Path:
        return self.work / "logs"

    # ---- processes ----

    def sh(self, args: list[str], log: str, timeout: float = 600, cwd: Path = REPO, check: bool = True,
           stdin: str | None = None) -> subprocess.CompletedProcess[str]:
        """Run a command with the test's podman settings; its output is appended to logs/<log>.log."""
        with (self.logs / f"{log}.log").open("a") as out:
            out.write(f"\n$ {' '.join(args)}\n")
            out.flush()
            done = subprocess.run(args, cwd=cwd, env=self.env, input=stdin, capture_output=True, text=True,
                                  timeout=timeout)
            out.write(done.stdout + done.stderr)
        if check and done.returncode != 0:
            tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
            raise CheckError(f"{' '.join(args[:3])} … exited {done.returncode} (logs/{log}.log):\n{tail}")
        return done

    def podman(self, *args: str, log: str = "podman", check: bool = True, stdin: str | None = None) -> str:
        return self.sh(["podman", *args], log, check=check, stdin=stdin).stdout

    def compose(self, files: tuple[str, ...], *args: str, timeout: float = 600) -> None:
        if args[0] == "down":
            save_logs(self)
        flags = [a for f in files for a in ("-f", f)]
        # podman-compose reports a failed podman command and goes on with exit 0: its output is
        # in the log, and every step below checks the containers and the bus for itself.
        self.sh(["podman-compose", COMPOSE_RUN_ARGS, "-p", PROJECT, *flags, *args], "compose", timeout, cwd=DOCKER)

    def container(self, service: str) -> str:
        names = self.podman("ps", "-a", "--filter", f"label=io.podman.compose.project={PROJECT}",
                            "--filter", f"label=com.docker.compose.service={service}", "--format", "{{.Names}}")
        found = names.split()
        if len(found) != 1:
            raise CheckError(f"expected one container of {service}, found {found}")
        return found[0]

    def inspect(self, name: str) -> dict[str, Any]:
        return json.loads(self.podman("inspect", name))[0]

    def ctl(self, identity: str, *args: str) -> subprocess.CompletedProcess[str]:
        return self.sh([str(APC), "ctl", *args, "--zenoh-config", str(ZENOH_DIR / f"zenoh-{identity}.json5"),
                        "--connect", ROUTER], "ctl", timeout=60, check=False)

    # ---- reporting ----

    def ok(self, name: str, detail: str) -> None:
        self.passed.append(name)
        print(f"deploy-test: ok    {name}: {detail}", flush=True)


def since(t: float) -> float:
    return time.monotonic() - t


def wait_for(what: str, probe: Callable[[], Any], timeout: float, every: float = 0.5) -> Any:
    """probe() until it returns something truthy (returned) or the time is up (CheckError)."""
    deadline = time.monotonic() + timeout
    last_error: Exception | None = None
    while True:
        try:
            value = probe()
            if value:
                return value
        except (CheckError, zenoh.ZError, OSError, ValueError, KeyError) as err:
            last_error = err
        if time.monotonic() > deadline:
            raise CheckError(f"{what}: not within {timeout:.0f} s" + (f" (last: {last_error})" if last_error else ""))
        time.sleep(every)


# ---- the bus, as an operator on the host ----

class Operator:
    """A Zenoh session with the shipped operator profile, through the router's published port."""

    def __init__(self, timeout: float) -> None:
        self.session = wait_for("an operator session through " + ROUTER, self._open, timeout)

    @staticmethod
    def _open() -> zenoh.Session:
        conf = zenoh.Config.from_file(str(ZENOH_DIR / "zenoh-operator.json5"))
        conf.insert_json5("connect/endpoints", json.dumps([ROUTER]))
        return zenoh.open(conf)

    def query(self, key: str) -> list[dict[str, Any]]:
        replies = self.session.get(key, timeout=2.0)
        return [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

    def one(self, key: str) -> dict[str, Any] | None:
        found = self.query(key)
        return found[0] if len(found) == 1 else None

    def close(self) -> None:
        self.session.close()


@contextmanager
def operator(timeout: float = 60.0) -> Iterator[Operator]:
    op = Operator(timeout)
    try:
        yield op
    finally:
        op.close()


def plant(op: Operator) -> dict[str, Any] | None:
    return op.one(f"plant/{PLANT}/status")


def service_status(op: Operator) -> dict[str, Any] | None:
    return op.one(f"apc/{PLANT}/status")


# ---- the steps ----

def preflight(run: Run) -> None:
    missing = [t for t in ("podman", "podman-compose", "mmdebstrap", "runc") if shutil.which(t) is None]
    if missing:
        raise UnfitError(f"not installed: {', '.join(missing)} (apt-get install podman podman-compose runc mmdebstrap)")
    if os.geteuid() != 0:
        raise UnfitError("run as root: the test uses rootful podman and mmdebstrap")


def ports_free(run: Run) -> None:
    """After prepare(), which removed a stack a previous run may have left: the ports are someone else's."""
    for port in PORTS:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                raise UnfitError(f"port {port} is in use on this machine: the stack publishes it")


def prepare(run: Run) -> None:
    """The work directory and the test's own podman configuration; a previous run's stack removed."""
    run.work.mkdir(parents=True, exist_ok=True)
    run.logs.mkdir(exist_ok=True)
    # The run root and podman's tmp hold unix sockets, whose paths must stay under 108 bytes: a
    # short directory under /run, one per work directory (two clones' runs never share one).
    short = run_dir(run)
    paths = {"graph": run.work / "storage", "run": short / "run", "tmp": short / "tmp",
             "networks": run.work / "networks"}
    (run.work / "containers.conf").write_text(CONTAINERS_CONF.format(**paths))
    (run.work / "storage.conf").write_text(STORAGE_CONF.format(**paths))
    run.env = dict(os.environ, CONTAINERS_CONF=str(run.work / "containers.conf"),
                   CONTAINERS_STORAGE_CONF=str(run.work / "storage.conf"))
    if (run.work / "storage").exists():
        remove_stack(run)
        if not run.reuse:
            reset_storage(run)


def save_logs(run: Run) -> None:
    """Each container's output into logs/<n>-<container>.log before the stack goes (n: the n-th down)."""
    run.downs += 1
    names = run.podman("ps", "-a", "--filter", f"label=io.podman.compose.project={PROJECT}",
                       "--format", "{{.Names}}", check=False).split()
    for name in names:
        done = run.sh(["podman", "logs", name], "podman", check=False)
        (run.logs / f"{run.downs}-{name}.log").write_text(done.stdout + done.stderr)


def run_dir(run: Run) -> Path:
    return Path("/run") / f"apc-deploy-test-{hashlib.sha256(str(run.work).encode()).hexdigest()[:8]}"


def remove_stack(run: Run) -> None:
    for files in (PAIR, SINGLE):
        run.sh(["podman-compose", "-p", PROJECT, *[a for f in files for a in ("-f", f)], "down", "-v"], "compose",
               cwd=DOCKER, check=False)


def reset_storage(run: Run) -> None:
    run.podman("system", "reset", "--force", check=False)
    for path in (run.work / "storage", run.work / "networks", run_dir(run)):
        shutil.rmtree(path, ignore_errors=True)


def build(run: Run) -> None:
    t = time.monotonic()
    tarball = run.work / "base.tar"
    if not (run.reuse and tarball.exists()):
        tarball.unlink(missing_ok=True)
        run.sh(["mmdebstrap", "--variant=minbase", "--include=python3,python3-venv", "bookworm", str(tarball)],
               "build")
    run.podman("import", str(tarball), BASE_IMAGE, log="build")
    base_s = since(t)

    t = time.monotonic()
    wheels = REPO / "wheels"
    shutil.rmtree(wheels, ignore_errors=True)  # only what pyproject lists now, nothing left from before
    run.sh([sys.executable, "-m", "pip", "wheel", "-q", ".", "-w", str(wheels)], "build")
    wheels_s = since(t)

    t = time.monotonic()
    run.compose(SINGLE, "build", "--build-arg", f"BASE_IMAGE={BASE_IMAGE}")
    build_s = since(t)
    images = {img for img in run.podman("images", "--format", "{{.Repository}}:{{.Tag}}").split()}
    wanted = {f"localhost/apc-{name}:latest" for name in ("service", "emulator", "viewer")}
    if not wanted <= images:
        raise CheckError(f"images missing after the build: {sorted(wanted - images)} (logs/compose.log)")
    total = base_s + wheels_s + build_s
    run.figures["images"] = f"{total:.0f} s (base {base_s:.0f}, wheels {wheels_s:.0f}, build {build_s:.0f})"
    if total > 360:
        raise CheckError(f"images built in {total:.0f} s, over the 6 min target")
    run.ok("images built", f"{total:.0f} s: base image {base_s:.0f} s, wheelhouse {wheels_s:.0f} s, "
           f"podman-compose build {build_s:.0f} s")


def images_hold_no_pip_configuration(run: Run) -> None:
    for name in ("service", "emulator", "viewer"):
        env = run.inspect(f"localhost/apc-{name}:latest")["Config"].get("Env") or []
        leaked = [e for e in env if e.startswith("PIP_")]
        if leaked:
            raise CheckError(f"apc-{name}: pip settings in the image's environment: {leaked}")
    probe = ("import os, subprocess, sys; "
             "print(subprocess.run([sys.executable, '-m', 'pip', 'config', 'list'], capture_output=True, "
             "text=True).stdout.strip() or '-'); "
             "print([p for p in ('/etc/pip.conf', '/etc/xdg/pip', '/tmp/wheels') if os.path.exists(p)])")
    out = run.podman("run", "--rm", "--entrypoint", "python", "localhost/apc-service:latest", "-c", probe).split("\n")
    if out[0] != "-" or out[1] != "[]":
        raise CheckError(f"pip configuration or the wheelhouse in the service image: {out[:2]}")
    run.ok("no pip configuration in the images", "no PIP_ variable, `pip config list` empty, no wheelhouse")


def up(run: Run, files: tuple[str, ...], services: tuple[str, ...]) -> float:
    """`up -d`; every container running; returns when the plant has applied a command (seconds)."""
    t = time.monotonic()
    run.compose(files, "up", "-d", "--no-build")
    for service in services:
        state = run.inspect(run.container(service))["State"]
        if state["Status"] != "running":
            raise CheckError(f"{service}: {state['Status']} after up (exit {state.get('ExitCode')}, logs/compose.log)")
    with operator() as op:
        wait_for("a command applied at the emulator", lambda: (plant(op) or {}).get("applied", 0) >= 1,
                 timeout=max(1.0, 60 - since(t)))
    return since(t)


def check_stack(run: Run, first_s: float) -> None:
    run.figures["first command"] = f"{first_s:.0f} s after up"
    run.ok("first command at the emulator", f"{first_s:.1f} s after `up` (target ≤ 60 s)")

    done = run.ctl("operator", "status", "--json")
    if done.returncode != 0:
        raise CheckError(f"apc ctl status as operator: exit {done.returncode}: {done.stderr.strip()}")
    status = json.loads(done.stdout)
    if status["plant_id"] != PLANT or status["redundancy"]["role"] != "single" or status["scans"] < 1:
        raise CheckError(f"status: plant {status['plant_id']}, role {status['redundancy']}, scans {status['scans']}")
    run.ok("status over the router port as operator",
           f"apc ctl status exit 0 via {ROUTER}: mode {status['mode']}, {status['scans']} scans")

    with operator() as op:
        before = plant(op) or {}
        time.sleep(3.0)
        after = plant(op) or {}
        ours = service_status(op) or {}
    if after.get("applied", 0) < before.get("applied", 0) + 2:
        raise CheckError(f"the emulator applied {before.get('applied')} then {after.get('applied')} commands in 3 s")
    run.ok("commands reach the emulator",
           f"the emulator's own count went {before['applied']} → {after['applied']} in 3 s "
           f"(the service sent {ours.get('scans')} scans' commands)")

    done = run.ctl("operator", "set-setpoint", "temperature", "11.2")
    value = setpoint(run)
    if done.returncode != 0 or value != 11.2:
        raise CheckError(f"operator set-setpoint: exit {done.returncode} ({done.stdout.strip()}), setpoint now {value}")
    ops_before = count_ops(run)
    done = run.ctl("viewer", "set-setpoint", "temperature", "11.4")
    value, ops_after = setpoint(run), count_ops(run)
    if done.returncode != 5 or value != 11.2 or ops_after != ops_before:
        raise CheckError(f"viewer set-setpoint: exit {done.returncode} (5 expected), setpoint {value}, "
                         f"requests logged {ops_before} → {ops_after}")
    run.ok("apc ctl: operator applies, viewer cannot send",
           "operator exit 0 (setpoint 11.2); viewer exit 5, setpoint unchanged, no request reached the service")

    with urllib.request.urlopen("http://127.0.0.1:9090/", timeout=10) as page:
        body = page.read().decode("utf-8", "replace")
        if page.status != 200 or "<html" not in body.lower():
            raise CheckError(f"viewer page: HTTP {page.status}, {len(body)} bytes")
    with socket.create_connection(("127.0.0.1", 9876), timeout=5):
        pass
    run.ok("viewer answers", f"http://127.0.0.1:9090/ HTTP 200 ({len(body)} bytes of HTML), proxy port 9876 open")

    for service, allowed in (("service", "/var/lib/apc"), ("emulator", None), ("viewer", None)):
        found = json.loads(run.podman("exec", "-i", run.container(service), "python", "-", stdin=INSIDE))
        uids = set(found["ids"]["Uid"]) | set(found["ids"]["Gid"])
        wrong = [p for p in found["writable"] if allowed is None or not (p == allowed or p.startswith(allowed + "/"))]
        if uids != {str(STATE_UID)} or wrong:
            raise CheckError(f"{service}: main process ids {found['ids']}, "
                             f"writable besides the state directory: {wrong}")
    run.ok("uid 10001, only the state directory writable",
           "service, emulator, viewer: PID 1 uid/gid 10001; writable: /var/lib/apc (service), nothing (others)")


def setpoint(run: Run, signal_name: str = "temperature") -> float | None:
    with operator() as op:
        status = wait_for("the service's status", lambda: service_status(op), timeout=30)
    return status["setpoints"][signal_name]


def volume_dir(run: Run, volume: str) -> Path:
    return Path(json.loads(run.podman("volume", "inspect", f"{PROJECT}_{volume}"))[0]["Mountpoint"])


def events(run: Run, volume: str = "apc-state") -> list[dict[str, Any]]:
    path = volume_dir(run, volume) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def count_ops(run: Run) -> int:
    return sum(e["kind"] in ("op_applied", "op_rejected") for e in events(run))


def check_ids(records: list[dict[str, Any]], where: str) -> None:
    ids = [e["id"] for e in records]
    if ids != list(range(1, len(ids) + 1)):
        raise CheckError(f"{where}: event ids are not 1..{len(ids)} without gap: {ids[:5]} … {ids[-5:]}")


def kill_main_process(run: Run, container: str) -> int:
    """kill -9 of the container's main process, as a crash would; returns its restart count before."""
    info = run.inspect(container)
    os.kill(info["State"]["Pid"], signal.SIGKILL)
    return info["RestartCount"]


def restarted(run: Run, container: str, count: int) -> bool:
    info = run.inspect(container)
    return info["RestartCount"] > count and info["State"]["Status"] == "running"


def check_kill_restart(run: Run) -> None:
    container = run.container("service")
    done = run.ctl("operator", "set-setpoint", "temperature", "11.3")
    if done.returncode != 0:
        raise CheckError(f"set-setpoint 11.3: exit {done.returncode}: {done.stdout.strip()} {done.stderr.strip()}")
    count = kill_main_process(run, container)
    t = time.monotonic()
    wait_for("the restart policy to start the service again", lambda: restarted(run, container, count), timeout=60)
    with operator() as op:
        status = wait_for("the restarted service's status",
                          lambda: (s := service_status(op)) and s["scans"] >= 1 and s, timeout=60)
    back_s = since(t)
    records = events(run)
    check_ids(records, "after kill -9")
    applied = [e for e in records if e["kind"] == "op_applied" and e["request"].get("value") == 11.3]
    later = [e for e in records if applied and e["id"] > applied[-1]["id"] and e["kind"] == "restarted"]
    if status["setpoints"]["temperature"] != 11.3 or not status["restored"] or not applied or not later:
        raise CheckError(f"after kill -9: setpoint {status['setpoints']['temperature']} (11.3 accepted before), "
                         f"restored {status['restored']}, logged request {bool(applied)}, restart logged {bool(later)}")
    run.figures["kill -9"] = f"back in {back_s:.0f} s"
    run.ok("kill -9 → restarted with its state",
           f"answering again {back_s:.1f} s after the kill; setpoint 11.3 of the request accepted just before; "
           f"event log ids 1..{len(records)} with the request and the restart")


def check_down_up(run: Run) -> None:
    before = events(run)
    run.compose(SINGLE, "down")
    volumes = run.podman("volume", "ls", "--format", "{{.Name}}").split()
    if f"{PROJECT}_apc-state" not in volumes:
        raise CheckError(f"the state volume is gone after `down`: {volumes}")
    up(run, SINGLE, ("zenoh-router", "emulator", "service", "viewer"))
    value = setpoint(run)
    after = events(run)
    check_ids(after, "after down/up")
    if value != 11.3 or after[: len(before)] != before or len(after) <= len(before):
        raise CheckError(f"after down/up: setpoint {value} (11.3 before), log {len(before)} → {len(after)} records")
    run.ok("down, up: the state kept", f"setpoint 11.3, event log {len(before)} → {len(after)} records continued")


def pair_view(op: Operator) -> tuple[dict[str, Any], dict[str, Any]] | None:
    primary, standbys = service_status(op), op.query(f"apc/{PLANT}/standby/status")
    if primary and len(standbys) == 1 and primary["redundancy"]["role"] == "primary" \
            and standbys[0]["redundancy"].get("in_sync"):
        return primary, standbys[0]
    return None


def check_pair(run: Run) -> None:
    run.compose(SINGLE, "down")
    up(run, PAIR, ("zenoh-router", "emulator", "service", "service-b", "viewer"))
    with operator() as op:
        primary, standby = wait_for("a primary and an in-sync standby", lambda: pair_view(op), timeout=60)
    names = {"a": "service", "b": "service-b"}
    first, second = primary["redundancy"]["instance"], standby["redundancy"]["instance"]
    run.ok("pair: a primary and an in-sync standby",
           f"primary {first} (epoch {primary['redundancy']['epoch']}), standby {second} in sync")

    done = run.ctl("operator", "set-setpoint", "temperature", "11.25")
    if done.returncode != 0:
        raise CheckError(f"set-setpoint on the pair: exit {done.returncode}: "
                         f"{done.stdout.strip()} {done.stderr.strip()}")
    old_epoch = primary["redundancy"]["epoch"]
    container = run.container(names[first])
    count = kill_main_process(run, container)
    with operator() as op:
        def handed_over() -> tuple[dict[str, Any], dict[str, Any]] | None:
            counters, status = plant(op), service_status(op)
            steps = (counters or {}).get("steps_by_epoch", {})
            newer = [int(e) for e in steps if int(e) > old_epoch]
            if status and newer and status["redundancy"]["instance"] == second:
                return counters, status
            return None

        counters, status = wait_for("the standby to take over", handed_over, timeout=30)
        steps = counters["steps_by_epoch"]
        new_epoch = min(int(e) for e in steps if int(e) > old_epoch)
        takeover = steps[str(new_epoch)][0] - steps[str(old_epoch)][1]
        if takeover > 2 or status["setpoints"]["temperature"] != 11.25:
            raise CheckError(f"takeover {takeover} plant steps (≤ 2), setpoint {status['setpoints']['temperature']} "
                             "(11.25 accepted before the kill)")
        run.figures["takeover"] = f"{takeover} plant step{'s' if takeover != 1 else ''}"
        run.ok("pair: kill -9 of the primary hands over",
               f"{second} primary at epoch {new_epoch}, {takeover} plant step(s) after epoch {old_epoch}'s last "
               "command (the plant's steps_by_epoch); setpoint 11.25 accepted just before the kill in force")
        wait_for("the killed instance to restart", lambda: restarted(run, container, count), timeout=60)
        rejoined = wait_for("the killed instance to rejoin as an in-sync standby", lambda: pair_view(op), timeout=60)
    if rejoined[1]["redundancy"]["instance"] != first:
        raise CheckError(f"the standby is {rejoined[1]['redundancy']['instance']}, not the restarted {first}")
    run.ok("pair: the killed instance rejoins", f"{first} restarted by its policy, standby in sync")


def check_down_v(run: Run) -> None:
    run.compose(PAIR, "down", "-v")
    left = [v for v in run.podman("volume", "ls", "--format", "{{.Name}}").split() if v.startswith(PROJECT + "_")]
    if left:
        raise CheckError(f"volumes left after `down -v`: {left}")
    up(run, SINGLE, ("zenoh-router", "emulator", "service", "viewer"))
    with operator() as op:
        status = wait_for("the service's status", lambda: service_status(op), timeout=30)
    # A new log: it may still be empty (a fresh start need not have logged anything yet).
    records = events(run) if (volume_dir(run, "apc-state") / "events.jsonl").exists() else []
    if status["restored"] or status["setpoints"]["temperature"] == 11.25 \
            or [e["id"] for e in records] != list(range(1, len(records) + 1)) \
            or any(e["kind"] == "op_applied" for e in records):
        raise CheckError(f"after down -v: restored {status['restored']}, "
                         f"setpoint {status['setpoints']['temperature']}, "
                         f"log {len(records)} records with {count_ops(run)} requests")
    run.compose(SINGLE, "down", "-v")
    run.ok("down -v: the state cleared", "volumes removed; the next up restored nothing (default setpoint, new log)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=REPO / "out" / "deploy-test",
                        help="work directory: podman's storage and config, the base tarball, logs/")
    parser.add_argument("--keep", action="store_true", help="keep the images, storage and base tarball afterwards")
    parser.add_argument("--reuse", action="store_true",
                        help="reuse a kept base tarball and image layers (the figures are then not a fresh build's)")
    args = parser.parse_args(argv)
    run = Run(args.work.resolve(), args.keep, args.reuse)
    steps = [build, images_hold_no_pip_configuration,
             lambda r: check_stack(r, up(r, SINGLE, ("zenoh-router", "emulator", "service", "viewer"))),
             check_kill_restart, check_down_up, check_pair, check_down_v]
    failure = None
    try:
        preflight(run)
        prepare(run)
        ports_free(run)
        for step in steps:
            step(run)
    except UnfitError as err:
        print(f"deploy-test: cannot run here: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # any error is a failed run: say it, clean up, print the figures
        failure = err
        run.logs.mkdir(parents=True, exist_ok=True)
        with (run.logs / "driver.log").open("a") as log:
            traceback.print_exc(file=log)
        print(f"deploy-test: FAIL  {type(err).__name__}: {err}" if not isinstance(err, CheckError)
              else f"deploy-test: FAIL  {err}", flush=True)
    finally:
        if run.env:
            save_logs(run)
            remove_stack(run)
            if not run.keep:
                reset_storage(run)
                (run.work / "base.tar").unlink(missing_ok=True)
                shutil.rmtree(REPO / "wheels", ignore_errors=True)
    run.figures["total"] = f"{since(run.t0) / 60:.1f} min"
    figures = ", ".join(f"{k} {v}" for k, v in run.figures.items())
    verdict = "FAILED" if failure else "passed"
    print(f"deploy-test: {verdict}: {len(run.passed)} checks passed{', then one failed' if failure else ''}; "
          f"{figures}" + (" (reused layers)" if run.reuse else ""), flush=True)
    return 1 if failure else 0


if __name__ == "__main__":
    sys.exit(main())
