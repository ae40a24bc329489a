"""A Flower deployment on this machine: SuperLink + SuperNodes on 127.0.0.1 with TLS and SuperNode authentication,
running a short modfl run through `flwr run` (docs/flower.md, "Loopback deployment").

Everything lives in one work directory: a private CA and the SuperLink's certificate (for 127.0.0.1 and localhost),
one P-384 key pair per SuperNode (registered with the SuperLink before the node starts), `FLWR_HOME` with the
connection, each node's state directory, the modfl config and the run directory. Every process this script starts is
stopped by its own id when the run ends or fails.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
APP = ROOT / "modfl" / "engines" / "flower" / "app"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certificates(d: Path) -> None:
    """A CA, and a server certificate signed by it for 127.0.0.1 / localhost (what the SuperLink presents)."""
    import ipaddress
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    now = dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP384R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "modfl loopback CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
          .not_valid_after(now + dt.timedelta(days=2))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP384R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=2))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM
    (d / "ca.crt").write_bytes(ca.public_bytes(pem))
    (d / "server.pem").write_bytes(cert.public_bytes(pem))
    (d / "server.key").write_bytes(key.private_bytes(pem, serialization.PrivateFormat.TraditionalOpenSSL,
                                                     serialization.NoEncryption()))
    (d / "server.key").chmod(0o600)


def check_tls(host: str, port: int, ca: Path) -> dict:
    """What a client sees at the SuperLink's port: a TLS handshake that verifies against our CA, and no answer to
    plain HTTP (so nothing is served unencrypted)."""
    import ssl
    ctx = ssl.create_default_context(cafile=str(ca))
    with socket.create_connection((host, port), timeout=10) as raw, ctx.wrap_socket(raw, server_hostname=host) as tls:
        verified = tls.version()
    with socket.create_connection((host, port), timeout=10) as raw:
        raw.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        raw.settimeout(5)
        try:
            answer = raw.recv(64)
        except (socket.timeout, ConnectionError):
            answer = b""
    return {"tls_version": verified, "plain_http_answered": answer.startswith(b"HTTP/")}


def make_node_key(d: Path, name: str) -> tuple[Path, Path]:
    """A SuperNode's P-384 key pair in OpenSSH format (what flower-supernode and `flwr supernode register` read)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    key = ec.generate_private_key(ec.SECP384R1())
    priv, pub = d / f"{name}.key", d / f"{name}.pub"
    priv.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.OpenSSH,
                                       serialization.NoEncryption()))
    priv.chmod(0o600)
    pub.write_bytes(key.public_key().public_bytes(serialization.Encoding.OpenSSH,
                                                  serialization.PublicFormat.OpenSSH))
    return priv, pub


def modfl_config(path: Path, clients: int, rounds: int, strategy: str, out: Path, model: str, preset: str,
                 opts: list[str]) -> None:
    """The run's resolved config (what `modfl train` with the same options would run), as the ServerApp reads it."""
    from modfl.core.rundir import dump_toml
    from modfl.session import resolve_config
    flags = {"model": model, "strategy": strategy, "clients": clients, "rounds": rounds, "seed": 0, "out": str(out),
             "name": "loopback", "eval_every": 0, "preset": preset or None}
    # options as modfl train takes them: "--name=value" or "--name" followed by "value"
    extra, key = {}, None
    for o in opts:
        if key is not None:
            extra[key], key = o, None
        elif "=" in o:
            k, _, v = o.lstrip("-").partition("=")
            extra[k.replace("-", "_")] = v
        else:
            key = o.lstrip("-").replace("-", "_")
    if key is not None:
        raise SystemExit(f"[loopback] option --{key} has no value")
    # resolved for the memory transport (no [transport] options), so the run's config.toml also re-runs in memory;
    # the ServerApp records transport = "flower-deployment" in [run] and its options in [transport]
    cfg = resolve_config(flags, extra, None)
    path.write_text(dump_toml(cfg))


def run_statuses(flwr) -> list[dict]:
    """`flwr ls`'s runs: id, status (`finished:completed`, `finished:failed`, ...) and its details."""
    r = flwr("ls", "loopback", "--format", "json", check=False, timeout=120)
    try:
        data = json.loads(r.stdout)
    except ValueError:
        return [{"unparsed": r.stdout[-2000:]}]
    return [{"run-id": x.get("run-id"), "status": x.get("status"), "details": x.get("status-details")}
            for x in data.get("runs", [])]


def kill_after_hello(procs: list, i: int, runs: Path, timeout: float = 600.0) -> None:
    """SIGKILL SuperNode `i` (and its ClientApp processes) once the ServerApp greeted the nodes: the run directory's
    message log has the hello replies."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        logs = list(runs.glob("*/flower_messages.csv"))
        if logs and "query.hello" in logs[0].read_text():
            p = procs[1 + i]            # procs[0] is the SuperLink, then the SuperNodes in order
            os.killpg(p.pid, signal.SIGKILL)
            print(f"[loopback] SIGKILLed SuperNode {i} (pid {p.pid})", flush=True)
            return
        time.sleep(0.5)


def _log_has(path: Path, *needles: str) -> bool:
    """`needles` appear in this order in the log at `path`."""
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return False
    at = 0
    for n in needles:
        at = text.find(n, at)
        if at < 0:
            return False
    return True


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` (from /proc): the SuperLink starts its SuperExec detached, in a session of its own,
    so a process group does not reach the ServerApp processes."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


class Supervisor(threading.Thread):
    """SuperNode `i` under a supervisor (systemd's `Restart=on-failure`, `RestartSec=restart_s`), SIGKILLed once it
    has received its first train message (a robot that crashes mid-phase).

    After the kill the SuperLink refuses the restarted node (same key) until the dead one's heartbeat expired, and the
    refused SuperNode exits; the supervisor starts it again (same key, state dir and partition) each time it exits,
    until the run ends. `attempts` records each restart: when, its exit code (None: still running) and its log."""

    def __init__(self, i: int, start_node, procs: list, logs: Path, restart_s: float, timeout: float = 900.0):
        super().__init__(daemon=True)
        self.i, self.start_node, self.procs, self.logs = i, start_node, procs, logs
        self.restart_s, self.timeout = restart_s, timeout
        self.stop = threading.Event()
        self.killed_at: float | None = None
        self.attempts: list[dict] = []

    def run(self) -> None:
        deadline = time.monotonic() + self.timeout
        first = self.logs / f"supernode{self.i}.log"
        # the train message is with the node (pulled and confirmed): its phase cannot finish without this node
        while not _log_has(first, "Receiving: train message", "Received successfully"):
            if self.stop.wait(0.2) or time.monotonic() > deadline:
                return
        p = self.procs[1 + self.i]
        os.killpg(p.pid, signal.SIGKILL)
        self.killed_at = time.time()
        print(f"[loopback] SIGKILLed SuperNode {self.i} (pid {p.pid}) with a train message in flight", flush=True)
        while not self.stop.wait(self.restart_s):
            if p.poll() is None:
                continue
            if self.attempts:
                self.attempts[-1]["exit"] = p.returncode
            name = f"supernode{self.i}-restart{len(self.attempts) + 1}"
            p = self.start_node(self.i, name)
            self.attempts.append({"log": name, "started": time.time(), "exit": None})

    def report(self) -> dict:
        for a in self.attempts:
            text = (self.logs / f"{a['log']}.log").read_text(errors="replace")
            a["accepted"] = "SuperNode ID:" in text
            # what Flower said when it refused the node (exit code 305: "Failed to activate SuperNode")
            errors = [ln for ln in text.splitlines() if "Exit Code" in ln or "Failed to" in ln]
            a["refusal"] = " / ".join(e.split(":", 1)[-1].strip() for e in errors)[-300:]
        return {"node": self.i, "killed_at": self.killed_at, "attempts": self.attempts}


def latest_round(runs: Path) -> int | None:
    """The round of the newest checkpoint under `runs` (None: none yet). latest.json is written atomically."""
    for ck in runs.glob("*/checkpoints/latest.json"):
        try:
            return int(json.loads(ck.read_text())["round"])
        except (OSError, ValueError, KeyError):
            return None
    return None


def kill_serverapp_after(link_pid: int, runs: Path, rnd: int, timeout: float) -> dict:
    """SIGKILL the ServerApp process once the run has checkpointed round `rnd`: the SuperLink and the SuperNodes keep
    running (a ServerApp host that crashed)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        at = latest_round(runs)
        if at is not None and at >= rnd:
            apps = [p for p in _descendants(link_pid) if "flwr-serverapp" in _cmdline(p)]
            if apps:
                for pid in apps:
                    os.kill(pid, signal.SIGKILL)
                at = latest_round(runs)       # what the run had checkpointed when it died
                print(f"[loopback] SIGKILLed the ServerApp (pid {apps}) after round {at}'s checkpoint", flush=True)
                return {"pids": apps, "checkpoint_round": at}
        time.sleep(0.2)
    raise SystemExit(f"[loopback] no checkpoint of round {rnd} within {timeout:.0f} s")


def first_run_killed(run_cmd: list[str], link_pid: int, work: Path, logs: Path, env: dict, rnd: int,
                     timeout: float) -> dict:
    """Submit the run, SIGKILL its ServerApp after round `rnd`'s checkpoint, and stop the streaming `flwr run` (as
    its user would with Ctrl-C once its server died)."""
    f = (logs / "flwr-run-killed.log").open("w")
    cli = subprocess.Popen([str(BIN / "flwr"), *run_cmd], stdout=f, stderr=subprocess.STDOUT, env=env, cwd=work,
                           start_new_session=True)
    try:
        killed = kill_serverapp_after(link_pid, work / "runs", rnd, timeout)
    finally:
        if cli.poll() is None:
            os.killpg(cli.pid, signal.SIGINT)
        try:
            cli.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(cli.pid, signal.SIGKILL)
            cli.wait()
        f.close()
    return killed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=None, help="keep everything here (default: a temp directory)")
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--strategy", default="adaptive")
    ap.add_argument("--model", default="toy")
    ap.add_argument("--preset", default="")
    ap.add_argument("--opt", action="append", default=[], help="a modfl train option, e.g. --opt=--scenes-per-client=1")
    ap.add_argument("--timeout", type=float, default=1500.0, help="give up after this many seconds")
    ap.add_argument("--run-config", action="append", default=[], metavar="KEY=VALUE",
                    help="a run-config entry of the modfl App, e.g. deadline-s=20 quorum=2")
    ap.add_argument("--kill-node", type=int, default=None, metavar="I",
                    help="SIGKILL SuperNode I once the nodes were greeted (a robot that leaves and never returns)")
    ap.add_argument("--restart-node", type=int, default=None, metavar="I",
                    help="SIGKILL SuperNode I once it received a train message, and restart it as a supervisor "
                         "would (same key, state dir and partition; again each time it exits)")
    ap.add_argument("--restart-s", type=float, default=5.0, help="the supervisor's RestartSec for --restart-node")
    ap.add_argument("--kill-serverapp-after-round", type=int, default=None, metavar="R",
                    help="SIGKILL the ServerApp once round R is checkpointed, then run the same flwr run again")
    ap.add_argument("--check-too-few", action="store_true",
                    help="first submit a run that needs one node more than there are: it must fail in one line "
                         "with the run failed in flwr ls")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="modfl-flower-loopback-"))
    work.mkdir(parents=True, exist_ok=True)
    home, certs = work / "flwr-home", work / "certs"
    for d in (home, certs):
        d.mkdir(exist_ok=True)
    env = dict(os.environ, FLWR_HOME=str(home), FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION="1",
               PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    env.setdefault("OMP_NUM_THREADS", "1")
    make_certificates(certs)
    port = _free_port()
    link = f"127.0.0.1:{port}"
    (home / "config.toml").write_text(f"""[superlink]
default = "loopback"

[superlink.loopback]
address = "{link}"
root-certificates = "{certs / 'ca.crt'}"
""")
    procs: list[subprocess.Popen] = []
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    t0 = time.monotonic()

    def start(name: str, cmd: list[str]) -> subprocess.Popen:
        f = (logs / f"{name}.log").open("w")
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=work, start_new_session=True)
        procs.append(p)
        print(f"[loopback] started {name} (pid {p.pid}), log {logs / (name + '.log')}", flush=True)
        return p

    def flwr(*a: str, check=True, timeout=300) -> subprocess.CompletedProcess:
        r = subprocess.run([str(BIN / "flwr"), *a], env=env, cwd=work, capture_output=True, text=True,
                           timeout=timeout)
        if check and r.returncode != 0:
            raise SystemExit(f"[loopback] flwr {' '.join(a)} failed: {(r.stderr or r.stdout).strip()[-2000:]}")
        return r

    supervisor: Supervisor | None = None
    try:
        start("superlink", [str(BIN / "flower-superlink"), "--host", "127.0.0.1", "--port", str(port),
                            "--ssl-ca-certfile", str(certs / "ca.crt"), "--ssl-certfile", str(certs / "server.pem"),
                            "--ssl-keyfile", str(certs / "server.key"), "--enable-supernode-auth",
                            "--disable-runtime-dependency-installation"])
        # the SuperLink is up once its Control API answers (a node list over TLS)
        deadline = time.monotonic() + 180
        while flwr("supernode", "list", "loopback", check=False, timeout=60).returncode != 0:
            if time.monotonic() > deadline or procs[0].poll() is not None:
                raise SystemExit(f"[loopback] the SuperLink did not come up; see {logs / 'superlink.log'}")
            time.sleep(2)
        tls = check_tls("127.0.0.1", port, certs / "ca.crt")
        print(f"[loopback] SuperLink speaks {tls['tls_version']} (verified against the generated CA); plain HTTP "
              f"{'ANSWERED' if tls['plain_http_answered'] else 'refused'}", flush=True)
        def start_node(i: int, name: str) -> subprocess.Popen:
            # the same key, ClientApp port, partition and state dir at every (re)start of node i
            return start(name, [str(BIN / "flower-supernode"), "--superlink", link,
                                "--root-certificates", str(certs / "ca.crt"),
                                "--auth-supernode-private-key", str(certs / f"node{i}.key"),
                                "--port", str(node_ports[i]),
                                "--node-config", f'partition-id={i} num-partitions={args.clients} '
                                                 f'state-dir="{work / "nodes" / f"node{i}"}"'])

        node_ports = [_free_port() for _ in range(args.clients)]
        for i in range(args.clients):
            _, pub = make_node_key(certs, f"node{i}")
            # node authentication: only registered public keys may connect
            flwr("supernode", "register", str(pub), "loopback")
            (work / "nodes" / f"node{i}").mkdir(parents=True, exist_ok=True)
            start_node(i, f"supernode{i}")
        cfg = work / "modfl.toml"
        modfl_config(cfg, args.clients, args.rounds, args.strategy, work / "runs", args.model, args.preset, args.opt)
        too_few = None
        if args.check_too_few:
            short = work / "modfl-too-many.toml"
            modfl_config(short, args.clients + 1, args.rounds, args.strategy, work / "runs-too-many", args.model,
                         args.preset, args.opt)
            r = flwr("run", str(APP), "loopback", "--run-config",
                     f'config="{short}" out="{work / "runs-too-many"}" wait-nodes-s=5', "--stream", check=False,
                     timeout=args.timeout)
            (logs / "flwr-run-too-few.log").write_text(r.stdout + r.stderr)
            too_few = {"log": r.stdout + r.stderr, "runs": run_statuses(flwr)}
        killer = None
        if args.kill_node is not None:
            killer = threading.Thread(target=kill_after_hello, args=(procs, args.kill_node, work / "runs"),
                                      daemon=True)
            killer.start()
        if args.restart_node is not None:
            supervisor = Supervisor(args.restart_node, start_node, procs, logs, args.restart_s, args.timeout)
            supervisor.start()
        extra = " ".join(args.run_config)
        run_cmd = ["run", str(APP), "loopback", "--run-config",
                   f'config="{cfg}" out="{work / "runs"}" wait-nodes-s=300 {extra}'.strip(), "--stream"]
        print(f"[loopback] flwr run ({args.clients} SuperNodes, {args.strategy}, {args.rounds} round(s))", flush=True)
        serverapp_killed = None
        if args.kill_serverapp_after_round is not None:
            serverapp_killed = first_run_killed(run_cmd, procs[0].pid, work, logs, env,
                                                args.kill_serverapp_after_round, args.timeout)
            serverapp_killed["runs"] = run_statuses(flwr)
            print("[loopback] the same flwr run again", flush=True)
        r = flwr(*run_cmd, check=False, timeout=args.timeout)
        if supervisor is not None:
            supervisor.stop.set()
        (logs / "flwr-run.log").write_text(r.stdout + r.stderr)
        summaries = sorted((work / "runs").glob("*/summary.json"))
        if r.returncode != 0 or not summaries:
            print(f"[loopback] the run did not finish (flwr run exit {r.returncode}); logs in {logs}", file=sys.stderr)
            print((r.stdout + r.stderr)[-3000:], file=sys.stderr)
            return 1
        s = json.loads(summaries[-1].read_text())
        print(f"[loopback] done in {time.monotonic() - t0:.0f} s: {s['rounds_completed']} round(s), "
              f"{s['bytes_total']} payload bytes, run directory {summaries[-1].parent}")
        registered = flwr("supernode", "list", "loopback", "--format", "json", check=False, timeout=60).stdout
        print(json.dumps({"run_dir": str(summaries[-1].parent), "wall_s": time.monotonic() - t0, "tls": tls,
                          "summary": s, "supernodes": registered, "too_few": too_few,
                          "killed": args.kill_node, "runs": run_statuses(flwr),
                          "restarted": supervisor.report() if supervisor is not None else None,
                          "serverapp_killed": serverapp_killed}), flush=True)
        return 0
    finally:
        if supervisor is not None:      # no restart after this point: it would outlive the clean-up
            supervisor.stop.set()
            supervisor.join(60)
        # the SuperLink's SuperExec and ServerApps run detached (a session of their own): stop them by id too
        below = _descendants(procs[0].pid) if procs else []
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        for pid in below:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if args.workdir is None and os.environ.get("MODFL_KEEP_LOOPBACK") != "1":
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
