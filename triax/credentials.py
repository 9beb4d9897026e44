"""Who may say what on the bus: per-service identities the router enforces, and the key rules.

The identity of a publisher is not what its payload says (any process can write a run id and
a session id) but what the router it connects through has checked: a user name and password
(``triax up``: new for every run, :class:`RunCredentials`) or a TLS certificate's common name
(``triax certs``: one certificate per service). The router's access control
(:func:`access_control`) then lets each service put only its own keys:

- ``ingest``: ``imu``, ``encoder``, ``reference``, ``magcal`` and ``attitude/board`` (the
  source's own estimate);
- ``estimate-<variant>``: ``attitude/<variant>`` and ``filter_state/<variant>``;
- ``evaluator``: ``eval/*`` and ``error/*`` (the per-sample error stream);
- every service: its own ``health/<service>`` and a liveliness token (``triax/live/*``);
- everyone may subscribe to (and receive) all of ``triax/**``. ``up`` (triax up's health
  watch) and ``reader`` (``triax status``, ``triax inspect`` on the bus) put nothing else.

A run's secrets live in a folder only its user can read (``0700``, files ``0600``), one per
bus port (:func:`run_dir`); each service is given the path of its own file at start
(``TRIAX_ZENOH_AUTH``), never the others'. The run holds a lock on its folder's ``run.lock``
for as long as it lives: a folder whose lock nobody holds is a run that was killed, its
secrets void (:func:`run_alive`; the next run on this host removes it).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import secrets
import shutil
import stat
import subprocess
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

from triax.schemas import keys

ESTIMATOR_PREFIX = "estimate-"
#: Subjects that put nothing but their health and their token.
READERS = ("up", "reader")
_LOOPBACK = re.compile(r"tcp/(?:127\.0\.0\.1|localhost):(\d+)$")
_LOCK = "run.lock"
_GRACE_S = 60.0  # a folder younger than this may be a run still writing its secrets


class CredentialError(ValueError):
    """A credentials file that is missing, malformed or readable by others."""


def service_keys(rig: str, service: str) -> list[str]:
    """The keys ``service`` may put (besides its liveliness token)."""
    own = [keys.health(rig, service)]
    if service == "ingest":
        return own + [keys.imu(rig), keys.encoder(rig), keys.reference(rig), keys.magcal(rig),
                      keys.attitude(rig, "board")]
    if service.startswith(ESTIMATOR_PREFIX):
        variant = service[len(ESTIMATOR_PREFIX):]
        return own + [keys.attitude(rig, variant), keys.filter_state(rig, variant)]
    if service == "evaluator":
        return own + [keys.evaluation(rig, "*"), keys.error(rig, "*")]
    if service in READERS:
        return []
    return own


def access_control(rig: str, services: Iterable[str], subject_field: str = "usernames") -> dict:
    """The router's ``access_control`` section: deny by default; everyone reads ``triax/**``
    and holds a liveliness token; each service puts only :func:`service_keys`. Subjects are
    the services, by user name (``usernames``) or certificate (``cert_common_names``)."""
    services = list(dict.fromkeys([*services, *READERS]))
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": [f"{keys.PREFIX}/**"]},
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "liveliness_token", "declare_liveliness_subscriber",
                      "declare_subscriber"], "key_exprs": [f"{keys.PREFIX}/**"]},
        {"id": "alive", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_token"], "key_exprs": [keys.live("*")]},
    ]
    subjects = [{"id": "everyone", subject_field: services}]
    policies = [{"rules": ["read", "receive", "alive"], "subjects": ["everyone"]}]
    for svc in services:
        puts = service_keys(rig, svc)
        if not puts:
            continue
        rules.append({"id": f"put-{svc}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": puts})
        subjects.append({"id": svc, subject_field: [svc]})
        policies.append({"rules": [f"put-{svc}"], "subjects": [svc]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def read_auth(path: str | os.PathLike) -> tuple[str, str]:
    """``(user, password)`` from a file holding ``user:password``; refuses a file that others
    than its owner may read (as ssh does with keys)."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise CredentialError(f"credentials {p}: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CredentialError(f"credentials {p} may be read by others "
                              f"({stat.filemode(mode)}); chmod 600 it")
    user, sep, password = text.partition(":")
    if not sep or not user or not password or "\n" in text:
        raise CredentialError(f"credentials {p}: expected one line user:password")
    return user, password


def _private_dir(path: Path) -> Path:
    """``path`` made (or found) as a folder of this user's that nobody else may enter."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
        raise CredentialError(f"{path} is not a folder of this user's: refusing to keep "
                              "secrets there")
    os.chmod(path, 0o700)
    return path


def runs_root() -> Path:
    """Where this user's runs keep their secrets (``$XDG_RUNTIME_DIR`` or the temp folder)."""
    base = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir())
    return base / f"triax-{os.getuid()}"


def run_dir(bus_port: int) -> Path:
    """The secrets of the run on ``bus_port`` (one run per port on a host)."""
    return runs_root() / f"bus-{bus_port}"


def run_alive(folder: Path) -> bool:
    """Whether the run whose secrets are in ``folder`` still lives (holds its lock)."""
    try:
        fd = os.open(folder / _LOCK, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def reader_auth(endpoints: Iterable[str]) -> str | None:
    """The read-only credentials of a live local run whose bus one of ``endpoints`` is, when
    this user started it (``triax status``, ``triax inspect`` on its bus find it by the
    port)."""
    for ep in endpoints:
        m = _LOOPBACK.match(ep)
        if m:
            folder = run_dir(int(m.group(1)))
            path = folder / "reader.auth"
            if path.is_file() and path.stat().st_uid == os.getuid() and run_alive(folder):
                return str(path)
    return None


def _remove_dead_runs(root: Path) -> None:
    """The secrets of this user's runs that were killed (their lock free, and older than a
    run takes to take it)."""
    for folder in root.glob("bus-*"):
        try:
            young = time.time() - folder.stat().st_mtime < _GRACE_S
        except OSError:
            continue
        if not young and not run_alive(folder):
            shutil.rmtree(folder, ignore_errors=True)


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)


class RunCredentials:
    """A run's secrets: a password per service, the router's dictionary and configuration
    (user/password authentication and :func:`access_control`), in :func:`run_dir`."""

    def __init__(self, bus_port: int, rig: str, services: Iterable[str]) -> None:
        self.dir = run_dir(bus_port)
        _remove_dead_runs(_private_dir(self.dir.parent))
        if self.dir.exists():  # a run that was killed: its secrets are void now
            shutil.rmtree(self.dir)
        _private_dir(self.dir)
        self._lock = os.open(self.dir / _LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        fcntl.flock(self._lock, fcntl.LOCK_EX)  # held while this process lives
        self.services = list(dict.fromkeys([*services, *READERS]))
        passwords = {s: secrets.token_urlsafe(24) for s in [*self.services, "router"]}
        for svc in self.services:
            _write_private(self.auth_file(svc), f"{svc}:{passwords[svc]}\n")
        dictionary = self.dir / "router.dict"
        _write_private(dictionary, "".join(f"{s}:{passwords[s]}\n" for s in self.services))
        config = {"transport": {"auth": {"usrpwd": {
            "user": "router", "password": passwords["router"],
            "dictionary_file": str(dictionary)}}},
            "scouting": {"multicast": {"enabled": False}},
            "access_control": access_control(rig, self.services)}
        self.router_config = self.dir / "router.json5"
        _write_private(self.router_config, json.dumps(config, indent=1))

    def auth_file(self, service: str) -> Path:
        return self.dir / f"{service}.auth"

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        if self._lock >= 0:
            os.close(self._lock)
            self._lock = -1


# ---- TLS: a CA and one certificate per service (``triax certs``) ---------------------------

def _openssl(*args: str, cwd: Path) -> None:
    res = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    if res.returncode:
        raise CredentialError(f"openssl {args[0]}: {res.stderr.strip().splitlines()[-1:]}")


def _key(name: str, cwd: Path) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out",
             f"{name}.key", cwd=cwd)
    os.chmod(cwd / f"{name}.key", 0o600)


def _certificate(name: str, common_name: str, hosts: Iterable[str], cwd: Path,
                 days: int) -> None:
    _key(name, cwd)
    _openssl("req", "-new", "-key", f"{name}.key", "-out", f"{name}.csr", "-subj",
             f"/CN={common_name}", cwd=cwd)
    san = ",".join([f"DNS:{h}" for h in hosts if not _is_ip(h)]
                   + [f"IP:{h}" for h in hosts if _is_ip(h)])
    (cwd / f"{name}.ext").write_text(f"subjectAltName={san}\n"
                                     "extendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", str(days), "-extfile",
             f"{name}.ext", cwd=cwd)
    (cwd / f"{name}.csr").unlink()
    (cwd / f"{name}.ext").unlink()


def _is_ip(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def make_certificates(out: Path, rig: str, services: Iterable[str], hosts: Iterable[str] = (),
                      days: int = 365) -> Path:
    """A CA, a router certificate (for ``hosts``, localhost and 127.0.0.1) and one certificate
    per service (its common name the service's name: the access control's subject), and the
    router's configuration ``router-tls.json5`` (mutual TLS, :func:`access_control` on the
    certificates' names). Returns that configuration's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    services = list(dict.fromkeys([*services, *READERS]))
    if not (out / "ca.key").exists():
        _key("ca", out)
        _openssl("req", "-x509", "-new", "-key", "ca.key", "-out", "ca.pem", "-days",
                 str(days), "-subj", "/CN=triax CA", cwd=out)
    names = ["localhost", "router", "127.0.0.1", *hosts]
    _certificate("router", "triax-router", names, out, days)
    for svc in services:
        _certificate(svc, svc, names, out, days)
    config = {
        "mode": "router",
        "listen": {"endpoints": ["${TRIAX_ROUTER_LISTEN}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str((out / "ca.pem").resolve()),
            "listen_private_key": str((out / "router.key").resolve()),
            "listen_certificate": str((out / "router.pem").resolve()),
            "enable_mtls": True, "verify_name_on_connect": True}}},
        "access_control": access_control(rig, services, "cert_common_names"),
    }
    path = out / "router-tls.json5"
    path.write_text("// made by triax certs: mutual TLS, each service puts only its own keys\n"
                    + json.dumps(config, indent=1) + "\n")
    return path
